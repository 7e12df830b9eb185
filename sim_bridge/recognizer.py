"""The image-based recognizer: recognition probability p̄ from the pixels of a rendered camera frame.

Choice: a principled detector, not a trained classifier. A classifier trained on our own renders would learn
whatever the renderer happens to make easy, and its confidence has no physical scale to check. The detector below
measures, from the pixels alone, the quantities that decide recognisability in electro-optical target acquisition
(Johnson criteria / target task performance), and turns them into a probability with the Johnson transfer function:

1. Background, clutter and noise: median and robust σ (MAD) of a ring of pixels around the region proposal, and
   the robust σ of its pixel-to-pixel differences.
2. Detection (matched filter): the target is the strongest contrast blob in the proposal, segmented at half its
   peak contrast (and above the clutter); its matched-filter SNR = Σ contrast / (σ_clutter·√n) over the n pixels
   of the blob. P_detect = Φ(SNR − τ_d): a Neyman-Pearson threshold test in unit-variance noise.
3. Resolution: edge sharpness gives the blur. For a Gaussian PSF of σ, an edge of contrast C peaks at a gradient
   C/(√(2π)·σ) (sampled: C·erf(1/(√2·σ))/2), so σ follows from the steepest gradient per contrast, measured along
   the two orthogonal directions best aligned with the target's edges (motion blur smears one direction only),
   less the recognizer's own prefilter, and less what noise adds to the steepest of k noisy gradients
   (σ_g·√(2·ln k), k ≈ √n edge pixels: without it, noise would look like sharp detail). The highest resolved
   spatial frequency ξ is where the blurred modulation C·exp(−2π²σ²ξ²) falls to τ_r times the pixel-to-pixel noise
   (sensor noise and the finest texture: what masks fine detail; haze lowers C, not this noise), capped at the
   Nyquist frequency 0.5 cycles/px (Johnson's two pixels per cycle).
4. Resolved cycles across the target N = √(blob area) · ξ (geometric mean over the two directions), and
   P_recognise = TTPF(N / N50) = x^E / (1 + x^E), E = 2.7 + 0.7·x, with N50 = 4 cycles (Johnson's recognition
   criterion). p̄ = P_detect · P_recognise: recognition presupposes detection.

So p̄ rises with pixels on target (N ∝ size) and falls with blur (ξ ∝ 1/σ), with haze (lower C against the same
sensor noise) and with noise. N50 = 4 is Johnson's; τ_r = 1 is the one calibrated constant: with the camera of
the configured standoff (50x, 1.5 km) the vehicle's blob spans about 6 px, N ≈ 1.9 and p̄ ≈ 0.13 (the paper: 0.124; an ideal
camera resolving 2 px per cycle would give N ≈ 2.9, TTPF 0.25). At 400x (≈ 45 px) p̄ → 1.
tests/test_recognizer.py checks these trends.

Region proposal: like the second stage of a two-stage detector, the recognizer scores a region (the window around
where the target is expected: the tracker's gate onboard, the simulator's projection here) and reads nothing but the
pixels in it; the box only says where to look, the size and sharpness are measured. A target whose centroid is not
in the image has no proposal and p̄ = 0. The per-step path renders only that window (sim_bridge.camera), so the
simulator can run far faster than real time.

OpenCV and numpy only, and nothing that renders: the recognizer reads pixels (sim_bridge.camera composes the two for
the simulator). The simulator imports this module and must not import torch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from kurl_msgs.config import CameraConfig

NYQUIST_CYCLES_PER_PX = 0.5
MIN_BLUR_PX = 0.3  # a pixel's own aperture (1/√12 px): no sharper edge can be measured


@dataclass(frozen=True)
class RecognizerConfig:
    ring_px: int = 4  # width of the background ring at the proposal's border
    n50_cycles: float = 4.0  # Johnson criterion for recognition (1 detect, 4 recognise, 6.4 identify)
    detect_snr: float = 5.0  # matched-filter threshold τ_d (a false-alarm rate of ~3e-7 per cell)
    resolve_ratio: float = 1.0  # τ_r: a frequency is resolved while the target's modulation exceeds τ_r·σ_noise
    prefilter_sigma_px: float = 0.7  # the recognizer's own smoothing before measuring contrast and edges
    noise_floor_dn: float = 0.5  # below the 8-bit quantisation noise σ is not measurable


@dataclass(frozen=True)
class Measurement:
    """What the recognizer measured in a proposal, and the probabilities it made of it."""

    detected: bool
    snr: float  # matched-filter SNR of the target blob
    contrast_dn: float  # peak contrast against the background
    clutter_dn: float  # robust σ of the background ring (prefiltered): the matched filter's noise
    noise_dn: float  # robust pixel-to-pixel σ in the ring (sensor noise and the finest texture)
    size_px: float  # √(blob area): the critical dimension
    blur_px: tuple[float, float]  # PSF σ along the two measured directions
    cutoff_cycles_per_px: float  # highest resolved spatial frequency (geometric mean of the two directions)
    cycles: float  # resolved cycles across the target
    p_detect: float
    p_recognise: float

    @property
    def probability(self) -> float:
        return self.p_detect * self.p_recognise


DEFAULT_RECOGNIZER = RecognizerConfig()
NOT_DETECTED = Measurement(False, 0.0, 0.0, 0.0, 0.0, 0.0, (0.0, 0.0), 0.0, 0.0, 0.0, 0.0)


def johnson_ttpf(cycles: float | np.ndarray, n50: float) -> float | np.ndarray:
    """Target transfer probability function P = x^E / (1 + x^E), E = 2.7 + 0.7·x, x = N / N50."""
    x = np.asarray(cycles, dtype=np.float64) / n50
    xe = np.power(x, 2.7 + 0.7 * x)
    out = xe / (1.0 + xe)
    return float(out) if out.ndim == 0 else out


def _erfinv(y: float) -> float:
    """Inverse error function for 0 <= y < 1 (Winitzki's approximation, polished by Newton steps on math.erf)."""
    a = 0.147
    ln = math.log(1.0 - y * y)
    t = 2.0 / (math.pi * a) + ln / 2.0
    x = math.sqrt(math.sqrt(t * t - ln / a) - t)
    for _ in range(2):
        x -= (math.erf(x) - y) / (2.0 / math.sqrt(math.pi) * math.exp(-x * x))
    return x


def _edge_sigma(gradient_per_contrast: float, prefilter_sigma_px: float) -> float:
    """PSF σ (px) of an edge from its steepest central difference per unit contrast, prefilter removed.

    A Gaussian-blurred step of contrast C has the central difference (I(x+1) − I(x−1))/2 ≤ C·erf(1/(√2·σ))/2
    (the sampled version of C/(√(2π)·σ)); invert it, then take the recognizer's own prefilter out in quadrature."""
    ratio = min(max(2.0 * gradient_per_contrast, 1e-6), 0.999)
    sigma_total = 1.0 / (math.sqrt(2.0) * _erfinv(ratio))
    return math.sqrt(max(sigma_total**2 - prefilter_sigma_px**2, MIN_BLUR_PX**2))


_SQRT_HALF = np.float32(math.sqrt(0.5))


def _prefilter_size(sigma_px: float) -> tuple[int, int]:
    """The prefilter's kernel: ±3σ rounded up (OpenCV's default for float images, ±4σ, costs more for nothing)."""
    r = max(1, math.ceil(3.0 * sigma_px))
    return (2 * r + 1, 2 * r + 1)


def _gradient_noise_gain(prefilter_sigma_px: float) -> float:
    """σ of the prefiltered Sobel gradient per unit σ of white pixel noise: the root sum of squares of the
    combined kernel (prefilter, then the Sobel derivative scaled to DN per pixel)."""
    r = math.ceil(4 * prefilter_sigma_px) + 2
    delta = np.zeros((2 * r + 1, 2 * r + 1), np.float32)
    delta[r, r] = 1.0
    smooth = cv2.GaussianBlur(
        delta, _prefilter_size(prefilter_sigma_px), prefilter_sigma_px, borderType=cv2.BORDER_CONSTANT
    )
    kernel = cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3, scale=0.125, borderType=cv2.BORDER_CONSTANT)
    return float(np.sqrt((kernel.astype(np.float64) ** 2).sum()))


def _abs_max(image: np.ndarray, mask: np.ndarray) -> float:
    lo, hi, _, _ = cv2.minMaxLoc(image, mask)
    return max(hi, -lo)


def _median(values: np.ndarray) -> float:
    """The (upper) median, by selection: np.median sorts and checks more than this needs."""
    k = values.size // 2
    return float(np.partition(values, k)[k])


def _robust_stats(values: np.ndarray) -> tuple[float, float]:
    """(median, 1.4826 · median absolute deviation): a σ that ignores the odd shrub in the ring."""
    centre = _median(values)
    return centre, 1.4826 * _median(np.abs(values - np.float32(centre)))


def _ring(image: np.ndarray, r: int) -> np.ndarray:
    return np.concatenate([image[:r].ravel(), image[-r:].ravel(), image[r:-r, :r].ravel(), image[r:-r, -r:].ravel()])


class Recognizer:
    """p̄ from the pixels of a region proposal (a window of the frame around the expected target)."""

    def __init__(self, cam: CameraConfig, cfg: RecognizerConfig = DEFAULT_RECOGNIZER) -> None:
        self.cam = cam
        self.cfg = cfg
        self._dilate = np.ones((3, 3), np.uint8)
        self._gradient_noise_gain = _gradient_noise_gain(cfg.prefilter_sigma_px)

    def probability(self, frame: np.ndarray) -> float:
        """p̄ in [0, 1] for a proposal (uint8/float gray, or BGR)."""
        return self.measure(frame).probability

    def measure(self, frame: np.ndarray) -> Measurement:
        """The measurements behind p̄ (module docstring, steps 1-4)."""
        cfg = self.cfg
        gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
        gray = gray.astype(np.float32, copy=False)
        r = cfg.ring_px
        if min(gray.shape) < 2 * r + 3:
            return NOT_DETECTED
        smooth = cv2.GaussianBlur(
            gray, _prefilter_size(cfg.prefilter_sigma_px), cfg.prefilter_sigma_px, borderType=cv2.BORDER_REPLICATE
        )
        # 1. background level and clutter (variation at the target's scale) from the ring
        background, clutter = _robust_stats(_ring(smooth, r))
        clutter = max(clutter, cfg.noise_floor_dn)
        # pixel-to-pixel variation (sensor noise and texture finer than the target's detail): what masks detail.
        # Mean |difference| (E|d| = σ_d·√(2/π)): a median of 8-bit differences is too coarsely quantised.
        rows = np.concatenate([gray[:r], gray[-r:]])
        mean_abs_diff = cv2.norm(rows[:, 1:], rows[:, :-1], cv2.NORM_L1) / (rows.shape[0] * (rows.shape[1] - 1))
        noise = max(mean_abs_diff * math.sqrt(math.pi) / 2.0, cfg.noise_floor_dn)
        # 2. the target: the strongest contrast in the proposal, segmented at half its peak and clear of the clutter
        inner = smooth[r:-r, r:-r] - np.float32(background)
        lo_val, hi_val, lo_loc, hi_loc = cv2.minMaxLoc(inner)
        polarity, (px, py) = (1.0, hi_loc) if hi_val >= -lo_val else (-1.0, lo_loc)
        peak_contrast = max(hi_val, -lo_val)
        threshold = max(0.5 * peak_contrast, 2.0 * clutter)
        if peak_contrast < threshold:
            return NOT_DETECTED
        # the connected region (8-neighbours) around the peak whose contrast is at least the threshold
        h, w = inner.shape
        mask = np.zeros((h + 2, w + 2), np.uint8)
        lo_diff, up_diff = (peak_contrast - threshold, 1e9) if polarity > 0 else (1e9, peak_contrast - threshold)
        n, _, _, (bx, by, bw, bh) = cv2.floodFill(
            inner,
            mask,
            (px, py),
            0,
            lo_diff,
            up_diff,
            8 | cv2.FLOODFILL_MASK_ONLY | cv2.FLOODFILL_FIXED_RANGE | 255 << 8,
        )
        # work on the blob's box, one pixel more each side (the edges lie on the blob's boundary)
        x0, y0, x1, y1 = max(bx - 1, 0), max(by - 1, 0), min(bx + bw + 1, w), min(by + bh + 1, h)
        blob = mask[y0 + 1 : y1 + 1, x0 + 1 : x1 + 1]
        signal = polarity * cv2.mean(inner[y0:y1, x0:x1], blob)[0] * n
        snr = signal / (clutter * math.sqrt(n))  # matched filter over the blob
        p_detect = 0.5 * math.erfc((cfg.detect_snr - snr) / math.sqrt(2.0))
        # 3. edge sharpness along the two orthogonal directions best aligned with the target's edges
        patch = smooth[r + y0 - 1 : r + y1 + 1, r + x0 - 1 : r + x1 + 1]  # the ring guarantees the extra pixel
        gx = cv2.Sobel(patch, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)[1:-1, 1:-1]
        gy = cv2.Sobel(patch, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)[1:-1, 1:-1]
        edge = cv2.dilate(blob, self._dilate)
        # the steepest of k noisy gradients overshoots by about σ_g·√(2·ln k): take that off, or noise looks sharp.
        # k ≈ √n of the n edge pixels: the steepest stretch of edge (one side, not the whole perimeter) competes
        overshoot = self._gradient_noise_gain * noise * math.sqrt(math.log(max(cv2.countNonZero(edge), 2)))
        m0, m90, m45, m135 = (
            max(_abs_max(g, edge) - overshoot, 0.0) for g in (gx, gy, (gx + gy) * _SQRT_HALF, (gx - gy) * _SQRT_HALF)
        )
        pair = (m0, m90) if m0 * m90 >= m45 * m135 else (m45, m135)
        blur = tuple(_edge_sigma(m / peak_contrast, cfg.prefilter_sigma_px) for m in pair)
        modulation = peak_contrast / (cfg.resolve_ratio * noise)
        if modulation <= 1.0:
            cutoff = 0.0
        else:
            cutoffs = [
                min(NYQUIST_CYCLES_PER_PX, math.sqrt(2.0 * math.log(modulation)) / (2.0 * math.pi * s)) for s in blur
            ]
            cutoff = math.sqrt(cutoffs[0] * cutoffs[1])
        # 4. resolved cycles across the target → Johnson
        size = math.sqrt(n)
        cycles = size * cutoff
        x = cycles / cfg.n50_cycles
        xe = x ** (2.7 + 0.7 * x)
        p_recognise = xe / (1.0 + xe)  # johnson_ttpf, in scalar arithmetic
        return Measurement(
            True, snr, peak_contrast, clutter, noise, size, (blur[0], blur[1]), cutoff, cycles, p_detect, p_recognise
        )


__all__ = ["Measurement", "Recognizer", "RecognizerConfig", "johnson_ttpf"]
