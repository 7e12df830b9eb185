"""`just bench`'s table: a row says whether its value meets the target beside it."""

from __future__ import annotations

from benchmarks.__main__ import Row, print_table


def test_rows_compare_their_value_with_the_target():
    assert Row("s", "rate", 2.5e6, "steps/s", ">= 2000000").met() == "yes"
    assert Row("s", "rate", 1.5e6, "steps/s", ">= 2000000").met() == "no"
    assert Row("s", "growth", 0.01, "%", "<= 5").met() == "yes"
    assert Row("s", "growth", 7.0, "%", "<= 5").met() == "no"
    assert Row("s", "not measured", None, "", ">= 1").met() == ""
    assert Row("s", "no target", 3.0, "").met() == ""
    assert Row("s", "a check", 1.0, "", "all 4", passed=False).met() == "no"


def test_the_table_prints_every_row_with_its_target(capsys):
    print_table([Row("soak", "controller resident memory growth", 0.061, "%", "<= 5", "60 -> 60 MiB")])
    out = capsys.readouterr().out
    assert "controller resident memory growth" in out and "<= 5" in out and "yes" in out
