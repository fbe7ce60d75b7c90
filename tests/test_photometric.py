"""The loop path's photometric refinement (features/_photometric.py, issue 11 at 10-20 % overlap): a keypoint
link resting on one strip of the frames is refined on the strip's pixels; a link the pixels do not confirm
stands only within the keypoint bound."""

import cv2
import numpy as np

import gapmap
from gapmap.features._covariance import corner_std
from gapmap.features._photometric import refine_link, refine_loop_link
from gapmap.features._types import PairResult, failed_pair
from gapmap.geometry import corners, host

W, H = 256, 192


def _texture(seed: int, size: int = 900) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.zeros((size, size), np.float32)
    for s, a in ((1.5, 1.0), (4.0, 2.0), (12.0, 3.0)):
        t += a * cv2.GaussianBlur(rng.standard_normal((size, size)).astype(np.float32), (0, 0), s)
    t = (t - t.min()) / (t.max() - t.min())
    return (255 * t).astype(np.float32)


def _frame(tex: np.ndarray, p: np.ndarray, light: bool = False) -> np.ndarray:
    """Frame pixel x shows texture point H(p) x; ``light``: a gain ramp across the frame (uneven lighting)."""
    im = cv2.warpAffine(tex, host.to_matrix(p)[:2], (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    if light:
        im = im * np.linspace(0.7, 1.1, W, dtype=np.float32)[None, :] + 10
    return np.clip(im, 0, 255).astype(np.uint8)


def _corner_err(a: np.ndarray, b: np.ndarray) -> float:
    c = np.asarray(corners(W, H))
    return float(np.linalg.norm(host.transform_points(a, c) - host.transform_points(b, c), axis=1).max())


P_I = np.array([1.0, 0.0, 150.0, 200.0])
P_J = np.array([1.02, 0.05, 150.0 + 212.0, 190.0])       # ~15 % of frame j inside frame i
TRUE = host.relative(P_I, P_J)                              # iHj
START = TRUE + np.array([0.004, -0.006, 1.0, -1.5])          # a keypoint link a few px off at the far corners


def test_refinement_recovers_a_low_overlap_link_under_uneven_light():
    tex = _texture(0)
    gi, gj = _frame(tex, P_I), _frame(tex, P_J, light=True)
    assert 0.1 < host.overlap_fraction(TRUE, W, H, 20) < 0.2
    assert _corner_err(START, TRUE) > 3.0
    params, ncc, n = refine_link(gi, gj, (1.0, 1.0), START, local_sigma=4.0)
    assert _corner_err(params, TRUE) < 0.5 and ncc > 0.8 and n > 2000


def _result(params: np.ndarray, std_target: float) -> PairResult:
    cov = np.diag([1e-6, 1e-6, 1.0, 1.0])
    cov *= (std_target / corner_std(params, cov, (W, H))) ** 2
    return PairResult(True, params, cov, 20, "ok", np.zeros((20, 2)), np.zeros((20, 2)), 60, 0.15)


def test_loop_link_refined_or_refused():
    cfg = gapmap.load_config()
    lp = cfg["loop"]
    tex = _texture(0)
    gi, gj = _frame(tex, P_I), _frame(tex, P_J, light=True)
    bound = lp["max_corner_std_unrefined_proc_px"]
    # a loose keypoint link the pixels confirm: refined to the truth
    r = refine_loop_link(_result(START, 2.0 * bound), gi, gj, (1.0, 1.0), (W, H), cfg)
    assert r.success and _corner_err(r.params, TRUE) < 0.5
    assert corner_std(r.params, r.cov, (W, H)) <= bound * (1 + 1e-9)  # and weighs as a link within the bound
    # the same link claiming to be precise: the well-correlated pixels put frame j > 3 px away, they disagree
    confident = refine_loop_link(_result(START, 0.3), gi, gj, (1.0, 1.0), (W, H), cfg)
    assert not confident.success and "disagree" in confident.reason
    # the same link claimed between frames that do not overlap at all (frame j from another texture):
    # nothing confirms it, so a loose link is refused and a tight one stands as the keypoints gave it
    other = _frame(_texture(1), P_J)
    loose = refine_loop_link(_result(START, 2.0 * bound), gi, other, (1.0, 1.0), (W, H), cfg)
    assert not loose.success and "not confirmed" in loose.reason
    tight = refine_loop_link(_result(START, 0.5 * bound), gi, other, (1.0, 1.0), (W, H), cfg)
    assert tight.success and np.array_equal(tight.params, START)
    # failures and the switch pass through untouched
    failed = failed_pair("too few inliers (3 < 12)", 10, 3)
    assert refine_loop_link(failed, gi, gj, (1.0, 1.0), (W, H), cfg) is failed
    off = gapmap.load_config()
    off["loop"]["photometric_refine"] = False
    res = _result(START, 2.0 * bound)
    assert refine_loop_link(res, gi, gj, (1.0, 1.0), (W, H), off) is res
