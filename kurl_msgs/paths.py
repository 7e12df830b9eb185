"""Where the repository keeps what the processes read and write: the configuration, the committed policies, the
reports and the run folders. Computed once here, so a module never works out the repository root itself."""

from __future__ import annotations

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
CONFIG_PATH = REPO_ROOT / "config" / "kurl.toml"
MODELS_DIR = REPO_ROOT / "models"
REPORTS_DIR = REPO_ROOT / "reports"
RUNS_DIR = REPO_ROOT / "runs"
CHECKPOINTS_DIR = MODELS_DIR / "checkpoints"

# the committed policies, by the controller name that flies them
DEFAULT_POLICIES = {
    "kurl": MODELS_DIR / "kurl_policy.onnx",
    "kurl_nosrm": MODELS_DIR / "kurl_nosrm.onnx",
}
