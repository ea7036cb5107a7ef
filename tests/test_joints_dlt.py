"""The DLT fit's reported reprojection RMS (what DPA's ``max_rms_px`` gate reads) against an independent computation.

RMS over the M point pairs: ``sqrt((1/M) Σ_i ‖H(src_i) − dst_i‖²)`` in destination pixels, computed here with our
own projective mapping from the returned ``H``.
"""
import numpy as np
import pytest

from dgbev_warp.dg.homography import fit_homographies, fit_homography


def _map(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    out = []
    for x, y in pts:
        u, v, w = h @ np.array([x, y, 1.0])
        out.append((u / w, v / w))
    return np.array(out)


def _rms(h: np.ndarray, src: np.ndarray, dst: np.ndarray) -> float:
    d = _map(h, src) - dst
    return float(np.sqrt(np.mean(d[:, 0] ** 2 + d[:, 1] ** 2)))


H_TRUE = np.array([[1.02, 0.03, 4.0], [-0.02, 0.98, -3.0], [2e-4, -1e-4, 1.0]])


def _noisy_pairs(m: int, sigma: float, seed: int):
    rng = np.random.default_rng(seed)
    src = rng.uniform([0, 0], [160, 90], (m, 2))
    return src, _map(H_TRUE, src) + rng.normal(0, sigma, (m, 2))


@pytest.mark.parametrize("m,sigma", [(6, 0.3), (25, 0.4), (60, 0.2)])
def test_reported_rms_is_the_rms_over_the_point_pairs(m, sigma):
    src, dst = _noisy_pairs(m, sigma, seed=m)
    fit = fit_homography(src, dst)
    assert fit.ok
    want = _rms(fit.H, src, dst)
    assert want > 0.05  # noisy data: a non-trivial residual
    assert fit.rms_px == pytest.approx(want, rel=1e-9)


def test_batched_masked_fit_reports_each_sets_own_rms():
    # the batched fit DPA uses: padded sets, a mask per set
    sets = [_noisy_pairs(m, 0.3, seed=100 + m) for m in (5, 12, 30)]
    p = max(len(s) for s, _ in sets)
    src = np.zeros((3, p, 2))
    dst = np.full((3, p, 2), 1e6)  # padding values must not matter
    valid = np.zeros((3, p), bool)
    for i, (s, d) in enumerate(sets):
        src[i, : len(s)], dst[i, : len(s)], valid[i, : len(s)] = s, d, True
    for fit, (s, d) in zip(fit_homographies(src, dst, valid), sets):
        assert fit.ok and fit.rms_px == pytest.approx(_rms(fit.H, s, d), rel=1e-9)


def test_max_rms_gate_uses_the_true_rms():
    # a residual of about 1.2 px: accepted with a gate above the true RMS, rejected ("residual") just below it
    src, dst = _noisy_pairs(40, 0.9, seed=7)
    loose = fit_homography(src, dst, max_rms_px=float("inf"))
    assert loose.ok
    rms = _rms(loose.H, src, dst)
    assert 1.0 < rms < 1.5
    assert fit_homography(src, dst, max_rms_px=1.001 * rms).ok
    tight = fit_homography(src, dst, max_rms_px=0.999 * rms)
    assert tight.status == "residual" and tight.rms_px == pytest.approx(rms, rel=1e-9)
    # with DPA's default gate (1 px) this data set is refused
    assert fit_homography(src, dst).status == "residual"
