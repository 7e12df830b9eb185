"""The trained artefacts an evaluation flies, found in models/ or given, and snapshotted for the runs."""

from __future__ import annotations

import hashlib
import shutil
from dataclasses import dataclass
from pathlib import Path

from kurl_msgs.paths import DEFAULT_POLICIES, MODELS_DIR


def file_digest(path: Path | None) -> str | None:
    """The first 16 hex digits of the file's SHA-256 (None for no file)."""
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16] if path is not None else None


@dataclass(frozen=True)
class ModelFiles:
    """The trained artefacts an evaluation uses (None where absent)."""

    policies: dict[str, Path]
    srm: Path | None
    correction: Path | None

    @classmethod
    def discover(
        cls, overrides: dict[str, Path] | None = None, srm: Path | None = None, correction: Path | None = None
    ) -> ModelFiles:
        """models/'s files (what `just train` writes), with any given paths instead."""
        policies = {name: path for name, path in DEFAULT_POLICIES.items() if path.exists()}
        policies.update(overrides or {})
        srm = srm or MODELS_DIR / "srm.npz"
        correction = correction or MODELS_DIR / "correction.npz"
        return cls(policies, srm if srm.exists() else None, correction if correction.exists() else None)

    def snapshot(self, folder: Path) -> ModelFiles:
        """Copies of every file under `folder`, named by content, for the runs to read.

        `just train` may rewrite models/ while an evaluation runs (it takes minutes): every run of one evaluation
        must fly the same files, the ones the cache specification names."""
        folder.mkdir(parents=True, exist_ok=True)

        def copy(path: Path | None) -> Path | None:
            if path is None:
                return None
            data = path.read_bytes()
            target = folder / f"{path.stem}-{hashlib.sha256(data).hexdigest()[:16]}{path.suffix}"
            if not target.exists():
                tmp = target.with_suffix(target.suffix + ".tmp")
                tmp.write_bytes(data)
                tmp.replace(target)
            shutil.copystat(path, target)
            return target

        return ModelFiles({name: copy(p) for name, p in self.policies.items()}, copy(self.srm), copy(self.correction))
