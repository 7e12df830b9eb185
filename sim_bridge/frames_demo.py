"""`python -m sim_bridge.frames_demo --save-frames DIR`: full camera frames of the KURL scene as PNGs, for people to
look at: 50x, 150x, 400x, blurred, hazy, defocused, and a wide 10x view with the horizon, each with the recognizer's
window and its p̄ drawn on."""

from __future__ import annotations

import argparse
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from kurl_msgs.config import CameraConfig, KurlConfig, load_config
from sim_bridge.camera import proposal_region
from sim_bridge.recognizer import Recognizer
from sim_bridge.render import DEFAULT_RENDER, CameraView, RenderConfig, render_frame, standoff_view


def save_frames(
    views: Iterable[CameraView],
    out_dir: str | Path,
    cam: CameraConfig,
    rng: np.random.Generator,
    box: bool = True,
    rc: RenderConfig = DEFAULT_RENDER,
) -> list[Path]:
    """Full frames as PNGs, with the target's box and the recognizer's p̄ drawn on a BGR copy."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    recognizer = Recognizer(cam)
    paths = []
    for i, view in enumerate(views):
        frame = render_frame(view, cam, rng, rc=rc)
        bgr = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        region = proposal_region(view, cam, rc)
        if box and region is not None:
            crop = frame[region.y0 : region.y1, region.x0 : region.x1]
            p = recognizer.probability(crop)
            cv2.rectangle(bgr, (region.x0, region.y0), (region.x1 - 1, region.y1 - 1), (0, 200, 255), 1)
            label = f"{view.zoom:.0f}x  p={p:.3f}  vis {view.visibility_m / 1000:.0f} km  rate {view.angular_rate_deg_s:.1f} deg/s"
            cv2.putText(bgr, label, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 200, 255), 1, cv2.LINE_AA)
        path = out / f"frame_{i:03d}_{view.zoom:.0f}x.png"
        cv2.imwrite(str(path), bgr)
        paths.append(path)
    return paths


def demo_views(cfg: KurlConfig) -> list[CameraView]:
    """The frames a person should look at: 50x, 150x, 400x, blurred, hazy, and a wide 10x view with the horizon."""
    return [
        standoff_view(cfg, 50.0),
        standoff_view(cfg, 150.0),
        standoff_view(cfg, 400.0),
        standoff_view(cfg, 400.0, angular_rate_deg_s=8.0, blur_direction_deg=20.0),
        standoff_view(cfg, 400.0, visibility_m=3000.0),
        standoff_view(cfg, 150.0, defocus_px=2.0),
        standoff_view(cfg, 10.0, aim_offset_deg=(6.0, 0.0)),
    ]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Render demonstration camera frames (PNG) of the KURL scene.")
    p.add_argument("--save-frames", required=True, metavar="DIR", help="directory for the PNGs")
    p.add_argument("--config", default=None, help="configuration file (default config/kurl.toml)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    cfg = load_config(args.config)
    for path in save_frames(demo_views(cfg), args.save_frames, cfg.camera, np.random.default_rng(args.seed)):
        print(path)


if __name__ == "__main__":
    main()
