"""The seed selection's score of every training seed's kurl_plus file at a given number of selection episodes per
scenario (`Chain.select_seeds` uses Preset.seed_select_episodes, 1,000): does the rule tell the seeds apart?

    python docs/experiments/seed_selection_episodes.py RUN_DIR EPISODES

RUN_DIR holds srm.npz, correction.npz, detection.npz and seeds/seed<k>/kurl_plus.onnx (`just train --seeds 5 --out
RUN_DIR`). Measured on runs/r16 (the committed models, 2026-12-24, one BLAS thread as `just train` runs it; 8 s a seed
at 1,000): at 100 episodes the scores are 6.08, 5.79, 5.79, 5.74, 5.90 for seeds 0-4 (seed 3 first); at 1,000 they are
4.85, 4.95, 4.95, 5.10, 4.79 (seed 4 first, seed 3 last), which is why the rule now uses 1,000 and seed 4 ships. The
learners' mean p is not above the prior's at 1,000 (1 − p 2.30-2.40 % against 2.33 %, seed 0 the only one better);
seeds 4 and 0 rank first on Ro after the signal loss (0.94, 1.09 % against 1.37 %).
"""

from __future__ import annotations

import os

# as `just train` runs it (policy_export.train): the world model's matrix products differ in the last bit with the
# BLAS's thread count, and a policy with near-equal logits turns that into other episodes (seed 4 scores 4.79 on one
# thread, 4.70 on two)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import sys
import time
from pathlib import Path

from kurl_msgs.config import load_config
from kurl_msgs.layout import LAYOUTS
from policy_export.correction import CorrectionNumpy
from policy_export.detection import DetectionNumpy
from policy_export.export import evaluate_policy_file
from policy_export.srm import SrmNumpy
from policy_export.train import POLICIES, PRESETS
from policy_export.validation import SEED_SELECTION_SEED, selection_score


def main(run: Path, episodes: int) -> None:
    cfg = load_config()
    layout = LAYOUTS[next(r for r in POLICIES if r.name == "kurl_plus").ppo(PRESETS["default"], 0).layout]
    srm, correction = SrmNumpy.load(run / "srm.npz"), CorrectionNumpy.load(run / "correction.npz")
    detection = DetectionNumpy.load(run / "detection.npz")
    for folder in sorted((run / "seeds").glob("seed*")):
        start = time.perf_counter()
        r = evaluate_policy_file(folder / "kurl_plus.onnx", cfg, srm, correction, detection, episodes,
                                 SEED_SELECTION_SEED, layout)  # fmt: skip
        print(
            f"{folder.name}: score {selection_score(r):.3f}  Ro {r.ro_percent:.3f}  lost {r.lost_frames_percent:.3f}  "
            f"1 - p {100 * (1 - r.p_mean):.3f}  first step p >= 0.9 {r.p_step_reaching_0_9}  "
            f"({time.perf_counter() - start:.0f} s)",
            flush=True,
        )


if __name__ == "__main__":
    main(Path(sys.argv[1]), int(sys.argv[2]))
