"""The disk cache of derived arrays (sim_bridge.array_cache): what it reads back is what was built, bit for bit, and
an entry that is damaged, stale or unwritable costs a rebuild, never a wrong array or an error."""

from __future__ import annotations

import os

import numpy as np
import pytest

from kurl_msgs.config import load_config
from sim_bridge import render
from sim_bridge.array_cache import cached_arrays, entry_key
from sim_bridge.camera import Camera


class Builder:
    def __init__(self) -> None:
        self.calls = 0

    def __call__(self) -> dict[str, np.ndarray]:
        self.calls += 1
        rng = np.random.default_rng(3)
        return {"u8": rng.integers(0, 256, (64, 48), dtype=np.uint8), "f": rng.standard_normal(10)}


def test_an_entry_is_built_once_and_read_back_bit_identical(tmp_path):
    build = Builder()
    first = cached_arrays("demo", "k" * 64, build, tmp_path)
    second = cached_arrays("demo", "k" * 64, build, tmp_path)
    assert build.calls == 1
    for name in ("u8", "f"):
        assert second[name].dtype == first[name].dtype and np.array_equal(second[name], first[name])


@pytest.mark.parametrize("damage", ["truncate", "flip", "garbage", "other key"])
def test_a_damaged_or_stale_entry_is_built_again_and_replaced(tmp_path, damage):
    build = Builder()
    expected = cached_arrays("demo", "k" * 64, build, tmp_path)
    (path,) = tmp_path.glob("demo-*.npz")
    data = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "flip":  # inside the stored array, where only the checksum can tell
        at = data.index(expected["u8"].tobytes()[:16]) + 100
        path.write_bytes(data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1 :])
    elif damage == "garbage":
        path.write_bytes(b"not a cache entry")
    else:
        cached_arrays("other", "z" * 64, build, tmp_path)
        os.replace(next(tmp_path.glob("other-*.npz")), path)
        build.calls -= 1
    again = cached_arrays("demo", "k" * 64, build, tmp_path)
    assert build.calls == 2
    assert all(np.array_equal(again[k], expected[k]) for k in expected)
    assert cached_arrays("demo", "k" * 64, build, tmp_path)["u8"].tobytes() == expected["u8"].tobytes()
    assert build.calls == 2  # the replaced entry is intact


def test_an_unwritable_cache_still_gives_the_arrays(tmp_path):
    blocker = tmp_path / "a file"
    blocker.write_text("")
    build = Builder()  # the cache folder cannot be made: its parent is a file
    assert cached_arrays("demo", "k" * 64, build, blocker / "cache")["u8"].shape == (64, 48)
    assert cached_arrays("demo", "k" * 64, build, blocker / "cache")["f"].shape == (10,)
    assert build.calls == 2


def test_the_key_covers_the_inputs_and_the_builders_source():
    assert entry_key("a", [Builder.__call__]) != entry_key("b", [Builder.__call__])
    assert entry_key("a", [Builder.__call__]) != entry_key("a", [Builder.__init__])
    assert entry_key("a", [Builder.__call__]) == entry_key("a", [Builder.__call__])


def test_the_scene_textures_from_the_cache_are_the_ones_built(tmp_path):
    rc = render._scene_of(Camera(load_config().camera).rc)
    built = render._texture_tiles(rc)
    key = entry_key(repr(rc), (render._texture_tiles, render._periodic_noise, render.quantised))
    cached_arrays("scene-textures", key, lambda: built, tmp_path)
    read = cached_arrays("scene-textures", key, lambda: pytest.fail("built again"), tmp_path)
    assert all(read[k].dtype == np.uint8 and np.array_equal(read[k], built[k]) for k in ("macro", "micro"))
    macro, micro = render._textures(rc)  # what the simulator renders with, through the checkout's own cache
    assert np.array_equal(macro.levels[0], built["macro"]) and np.array_equal(micro.levels[0], built["micro"])
