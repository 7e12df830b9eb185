"""Where the repository keeps what the processes read and write: the configuration, the committed policies, the
reports and the run folders. Computed once here, so a module never works out the repository root itself."""

from __future__ import annotations

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
CONFIG_PATH = REPO_ROOT / "config" / "kurl.toml"
MODELS_DIR = REPO_ROOT / "models"
REPORTS_DIR = REPO_ROOT / "reports"
RUNS_DIR = REPO_ROOT / "runs"
CACHE_DIR = RUNS_DIR / "cache"  # derived data any process may rebuild (sim_bridge.array_cache)
CHECKPOINTS_DIR = MODELS_DIR / "checkpoints"

# the committed policies, by the controller name that flies them
DEFAULT_POLICIES = {
    "kurl": MODELS_DIR / "kurl_policy.onnx",
    "kurl_nosrm": MODELS_DIR / "kurl_nosrm.onnx",
    "kurl_plus": MODELS_DIR / "kurl_plus.onnx",
}
CONTROLLER_NAMES = ("kurl", "kurl_nosrm", "kurl_plus", "onnx", "kalman", "pid")
# `just hil`'s controller when none is named: the committed learned policy (reports/results.json: the higher mean p in
# 14 of 18 full-simulator protocols, one collapse), flown when its policy file is there (else the Kalman-PID)
DEFAULT_CONTROLLER = "kurl_plus"
