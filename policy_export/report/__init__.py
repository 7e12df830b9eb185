"""The report of `just eval`: PNG figures in the paper's layout and paper_comparison.md, from results.json alone, so
the report can be rebuilt without rerunning the experiments (`python -m policy_export.report`).

Figures (figures.py, the paper's numbers): fig5_cle_<backend>.png (CLE box plots per scenario, Fig. 5) and
fig5_pointing_<backend> (the same in degrees), fig6_ro_<backend>.png (Ro violins per inFoV/outFoV, Fig. 6),
fig7_p_over_time.png (Fig. 7), fig8_training_speed.png (Fig. 8), zoom_over_time.png. The markdown's sections:
findings.py (headline, where KURL loses and wins, the target checks), tables.py (the paper's tables and ours),
plus_tables.py (KURL+ against Kalman-PID against the limit) and variant_tables.py (the training seeds, the ablations);
document.py puts them together. The limit (the truth-fed bound) is drawn and tabled beside the methods, labelled as
the bound, and is in no test or ranking.
"""
