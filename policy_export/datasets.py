"""Training data for the state recognition model: simulator-like camera states, rendered, labelled by the recognizer.

Each sample is one camera frame of the tracking scenario: the UAV at 1.0–2.2 km slant range and about
300 m above the vehicle, the gimbal pointed at the vehicle with an error from centred to outside the image, any zoom
in [z_min, z_max] (log-uniform: the policy spends its time anywhere from 10x to 400x), the line-of-sight rates of
tracking and slewing (motion blur), autofocus error (defocus), haze and the `uav` disturbance's vibration. The frame
is rendered over the recognizer's window only (sim_bridge.render; the pixels are those of the full frame) and labelled
with the recognizer's p̄ (0 when the target is not in the image). The SRM sees only [Δd, ζ, θ, z, f], so it learns
p̄'s expectation over the rest, i.e. over this distribution: keep it close to what the simulator produces.
"""

from __future__ import annotations

import math
import time

import numpy as np

from kurl_msgs import geometry as geo
from kurl_msgs.config import KurlConfig
from policy_export.srm import srm_features
from sim_bridge.camera import recognition_prob
from sim_bridge.recognizer import Recognizer
from sim_bridge.render import CameraView


def sample_views(n: int, cfg: KurlConfig, rng: np.random.Generator) -> tuple[list[CameraView], dict[str, np.ndarray]]:
    """n camera views of the tracking scenario, and their states (uav_pos, target_pos, the gimbal's encoder angles,
    ...) as arrays."""
    cam = cfg.camera
    slant = rng.uniform(1000.0, 2200.0, n)
    altitude = np.clip(rng.normal(cfg.uav.altitude_agl_m, 15.0, n), 200.0, 400.0)
    horizontal = np.sqrt(np.maximum(slant**2 - altitude**2, 1.0))
    bearing = rng.uniform(0.0, 2.0 * math.pi, n)  # from the vehicle to the UAV
    target = np.zeros((n, 3))
    target[:, :2] = rng.uniform(-3000.0, 3000.0, (n, 2))  # anywhere on the ground texture
    uav = target + np.stack([horizontal * np.cos(bearing), horizontal * np.sin(bearing), -altitude], axis=1)
    # a gentle orbit: wings banked a few degrees, nose along the tangent
    body = geo.euler_to_matrix(
        rng.normal(0.0, math.radians(4.0), n), rng.normal(0.0, math.radians(2.0), n), bearing + math.pi / 2.0
    )
    camera = geo.camera_position(uav, body, cam)
    zoom = np.exp(rng.uniform(math.log(cam.zoom_min), math.log(cam.zoom_max), n))
    # pointing error as a fraction of the half field of view: mostly near the centre (tracking), some outside
    half_h = np.radians(geo.hfov_deg(zoom, cam)) / 2.0
    half_v = np.arctan(np.tan(half_h) * cam.image_height_px / cam.image_width_px)
    near = rng.random(n) < 0.7
    frac = np.where(near[:, None], rng.normal(0.0, 0.3, (n, 2)), rng.uniform(-1.6, 1.6, (n, 2)))
    pitch, yaw = geo.look_angles(target - camera)
    pitch = pitch + np.degrees(frac[:, 0] * half_v)
    yaw = yaw + np.degrees(frac[:, 1] * half_h)
    roll = rng.normal(0.0, 2.0, n)
    vibration = rng.normal(0.0, cfg.gimbal.vibration_deg, (n, 2)) * (rng.random(n) < 0.5)[:, None]
    cam_to_world = geo.camera_to_world(pitch + vibration[:, 0], yaw, roll + vibration[:, 1])
    # line-of-sight rate during the exposure: the orbit's ~1.7°/s, and slews (α·a/z per 0.1 s, the plant's lag)
    slewing = rng.random(n) < 0.35
    rate = np.abs(rng.normal(1.7, 1.0, n)) + slewing * rng.uniform(0.0, 5.0 * cfg.action.alpha / zoom, n)
    defocus = np.where(rng.random(n) < 0.2, rng.uniform(0.0, 1.5, n), 0.0)  # autofocus hunting
    visibility = np.exp(rng.uniform(math.log(8000.0), math.log(20000.0), n))
    heading = rng.uniform(0.0, 2.0 * math.pi, n)
    size = (cfg.target.length_m, cfg.target.width_m)
    views = [
        CameraView(
            camera_pos=camera[i],
            cam_to_world=cam_to_world[i],
            zoom=float(zoom[i]),
            angular_rate_deg_s=float(rate[i]),
            target_pos=target[i],
            target_heading_rad=float(heading[i]),
            visibility_m=float(visibility[i]),
            defocus_px=float(defocus[i]),
            blur_direction_deg=float(rng.uniform(0.0, 180.0)),
            target_size_m=size,
        )
        for i in range(n)
    ]
    _, _, visible = geo.target_in_image(target, heading, camera, cam_to_world, zoom, cam)
    # the gimbal's encoders read the commanded pointing: the vibration is what they do not see
    states = {
        "uav_pos": uav,
        "target_pos": target,
        "camera_pitch_deg": pitch,
        "camera_yaw_deg": yaw,
        "camera_roll_deg": roll,
        "zoom": zoom,
        "visible": visible,
        "slant_range_m": slant,
        "visibility_m": visibility,
        "angular_rate_deg_s": rate,
        "defocus_px": defocus,
        "target_heading_rad": heading,
    }
    return views, states


def make_srm_dataset(
    n: int, cfg: KurlConfig, rng: np.random.Generator, recognizer: Recognizer | None = None
) -> dict[str, np.ndarray]:
    """n samples: features [n, 5] (srm_features), labels [n] (recognizer p̄), the sampled states, and `wall_s`."""
    start = time.perf_counter()
    recognizer = recognizer or Recognizer(cfg.camera)
    views, states = sample_views(n, cfg, rng)
    labels = np.array(
        [
            recognition_prob(v, cfg.camera, rng, recognizer) if seen else 0.0
            for v, seen in zip(views, states["visible"])
        ],
        dtype=np.float32,
    )
    features = srm_features(
        states["uav_pos"], states["target_pos"], states["camera_pitch_deg"], states["zoom"], states["visible"]
    )
    return {"features": features, "labels": labels, **states, "wall_s": np.array(time.perf_counter() - start)}
