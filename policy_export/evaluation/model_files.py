"""The trained artefacts an evaluation flies, found in models/ or given, and snapshotted for the runs.

Beside the committed policies, `just train --seeds K` leaves every training seed's policies in
models/seeds/seed<k>/ (with models/seeds/selection.json: which seed the selection rule copied to models/), and
`just train --ablations` leaves kurl_plus's ablations in models/ablations/<name>.onnx; each is found as a policy of its
own, named as protocols.seed_method and protocols.ablation_method say.
"""

from __future__ import annotations

import hashlib
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

from kurl_msgs.config import KurlConfig
from kurl_msgs.paths import DEFAULT_POLICIES, MODELS_DIR
from policy_export.evaluation.protocols import SEEDED_METHODS, ablation_method, seed_method

SEED_FOLDER = re.compile(r"^seed(\d+)$")


def file_digest(path: Path | None) -> str | None:
    """The first 16 hex digits of the file's SHA-256 (None for no file)."""
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16] if path is not None else None


def policy_digest(path: Path | None) -> str | None:
    """file_digest of an ONNX policy's graph and weights, its metadata left out: the same policy exported by another
    revision (the metadata records the revision) has the same policy digest and another file digest."""
    if path is None:
        return None
    import onnx

    model = onnx.load(str(path))
    del model.metadata_props[:]
    return hashlib.sha256(model.SerializeToString(deterministic=True)).hexdigest()[:16]


@dataclass(frozen=True)
class ModelFiles:
    """The trained artefacts an evaluation uses (None where absent)."""

    policies: dict[str, Path]
    srm: Path | None
    correction: Path | None
    detection: Path | None = None  # the camera tracker's detection model of the world model
    selection: Path | None = None  # seeds/selection.json: the seed `just train --seeds` selected per method

    @classmethod
    def discover(
        cls,
        overrides: dict[str, Path] | None = None,
        srm: Path | None = None,
        correction: Path | None = None,
        detection: Path | None = None,
        folder: Path = MODELS_DIR,
    ) -> ModelFiles:
        """`folder`'s files (what `just train` writes there: models/ by default), with any given paths instead."""
        policies = {name: folder / path.name for name, path in DEFAULT_POLICIES.items()}
        policies = {name: path for name, path in policies.items() if path.exists()}
        policies.update(overrides or {})
        policies.update(variant_policies(folder))
        found = [
            path or folder / name
            for path, name in ((srm, "srm.npz"), (correction, "correction.npz"), (detection, "detection.npz"))
        ]
        selection = folder / "seeds" / "selection.json"
        return cls(policies, *(path if path.exists() else None for path in found),
                   selection if selection.exists() else None)  # fmt: skip

    def problems(self, cfg: KurlConfig) -> list[str]:
        """Every file here that its runs could not use, and why: each model loaded as the world model loads it, each
        policy as the onboard controller does (firmware_sim's ModelError). An evaluation refuses them before it starts
        a run, instead of failing its tasks minutes in."""
        from firmware_sim.controllers.onnx_policy import ModelError, OnnxPolicyController
        from policy_export.correction import CorrectionNumpy
        from policy_export.detection import DetectionNumpy
        from policy_export.srm import SrmNumpy

        found = []
        for path, model in ((self.srm, SrmNumpy), (self.correction, CorrectionNumpy), (self.detection, DetectionNumpy)):
            if path is not None:
                try:
                    model.load(path)
                except Exception as exc:  # numpy and zipfile raise their own types for damaged files
                    found.append(f"{path}: cannot be loaded ({type(exc).__name__}: {exc})")
        for name, path in self.policies.items():
            try:
                OnnxPolicyController(cfg, path)
            except ModelError as exc:
                found.append(f"{name}: {exc}")
        return found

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

        return ModelFiles(
            {name: copy(p) for name, p in self.policies.items()},
            copy(self.srm),
            copy(self.correction),
            copy(self.detection),
            self.selection,
        )


def variant_policies(folder: Path) -> dict[str, Path]:
    """The training seeds' policies (seeds/seed<k>/) and the ablations (ablations/*.onnx) under `folder`, by method
    name, seeds in their order."""
    found: dict[str, Path] = {}
    seeds = sorted((int(m.group(1)), d) for d in (folder / "seeds").glob("seed*") if (m := SEED_FOLDER.match(d.name)))
    for seed, directory in seeds:
        for method in SEEDED_METHODS:
            path = directory / DEFAULT_POLICIES[method].name
            if path.is_file():
                found[seed_method(method, seed)] = path
    for path in sorted((folder / "ablations").glob("*.onnx")):
        found[ablation_method(path.stem)] = path
    return found


@dataclass(frozen=True)
class RunInputs:
    """The contents of the files one job reads, so that it can run on a machine that has none of them (a sweep's
    task on another node) and still fly exactly what the cache specification names."""

    config: bytes
    policy: bytes | None = None
    srm: bytes | None = None
    correction: bytes | None = None
    detection: bytes | None = None

    @classmethod
    def read(cls, config: Path, models: ModelFiles, method: str, world_model: bool) -> RunInputs:
        """`config` and `method`'s policy; the SRM, correction and detection models for a world-model job."""
        policy = models.policies.get(method)

        def read(path: Path | None) -> bytes | None:
            return path.read_bytes() if path is not None else None

        if not world_model:
            return cls(config.read_bytes(), read(policy))
        return cls(config.read_bytes(), read(policy), read(models.srm), read(models.correction), read(models.detection))

    def write(self, folder: Path, method: str) -> tuple[Path, ModelFiles]:
        """The files under `folder`: the configuration's path and the ModelFiles of `method`."""
        paths = {}
        for name, data in (("kurl.toml", self.config), ("policy.onnx", self.policy), ("srm.npz", self.srm),
                           ("correction.npz", self.correction), ("detection.npz", self.detection)):  # fmt: skip
            if data is not None:
                paths[name] = folder / name
                paths[name].write_bytes(data)
        policies = {method: paths["policy.onnx"]} if "policy.onnx" in paths else {}
        return paths["kurl.toml"], ModelFiles(
            policies, paths.get("srm.npz"), paths.get("correction.npz"), paths.get("detection.npz")
        )
