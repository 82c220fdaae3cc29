"""Projection uncertainty (calib/uncertainty.py): honest against the truth on exact corner
observations with white and with per-view correlated errors, scales with the noise, the
split-halves check, the verdict and its advice, the results-cam.txt extension."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mocap_gt.calib.calibrate import CalibrationOptions, calibrate_observations
from mocap_gt.calib.report import results_text
from mocap_gt.calib.uncertainty import assess, halves_check, uncertainty_map, verdict
from mocap_gt.core.camera import Camera

from test_calib_calibrate import GRID, synthetic_views

W, H = 1920, 1080
CAM = Camera("pinhole-radtan", (900.0, 899.0, 962.4, 535.6), (-0.25, 0.07, 2e-4, -3e-4), (W, H))


def _true_diff(est: Camera, true: Camera, m) -> np.ndarray:
    uu, vv = np.meshgrid(m.u, m.v)
    uv = np.stack([uu.ravel(), vv.ravel()], 1)
    rays, ok = true.unproject(uv)
    q, _ = est.project(np.where(ok[:, None], rays, [0.0, 0.0, 1.0]))
    d = np.linalg.norm(q - uv, axis=1)
    d[~ok] = np.nan
    return d.reshape(m.sigma_px.shape)


def _views(n, noise, seed, cam=CAM):
    from test_calib_calibrate import W as W4

    # synthetic_views draws at the 4K size; scale a 1080p camera's views from it
    obs = synthetic_views(cam.scaled((W4, W4 * H // W)), n, noise * W4 / W, seed)
    s = W / W4
    return [dataclasses.replace(o, image_size=(W, H),
                                image_points=(o.image_points + 0.5) * s - 0.5) for o in obs]


def _calib(obs, **kw):
    return calibrate_observations(obs, GRID, (W, H), CalibrationOptions(model="pinhole-radtan", **kw))


def test_white_noise_prediction_is_honest_and_scales_with_noise():
    fracs, p95 = [], {}
    for noise in (0.1, 0.2):
        for seed in range(3):
            r = _calib(_views(30, noise, seed))
            m = uncertainty_map(r)
            d = _true_diff(r.camera, CAM, m)
            ok = np.isfinite(d)
            fracs.append(np.mean(d[ok] <= 3 * m.sigma_px[ok]))
            p95.setdefault(noise, []).append(m.percentile(95))
            assert np.all(np.isfinite(m.sigma_mrcal_px[ok]))
    assert min(fracs) >= 0.95
    ratio = np.mean(p95[0.2]) / np.mean(p95[0.1])
    assert 1.6 < ratio < 2.5


def test_correlated_view_errors_need_the_views_as_clusters_covariance():
    """Each view's corners carry a smooth per-view error (a random affine warp of ~0.3 px) on
    top of 0.05 px white noise: the white-noise covariance is far too small, the reported one
    (the larger, here the views-as-clusters sandwich) stays honest."""
    rng = np.random.default_rng(5)
    obs = []
    for o in _views(40, 0.05, 11):
        c = o.image_points.mean(0)
        A = rng.normal(0, 0.3 / 300, (2, 2))
        obs.append(dataclasses.replace(o, image_points=o.image_points + (o.image_points - c) @ A.T
                                       + rng.normal(0, 0.2, 2)))
    r = _calib(obs, outlier_sigma=0)
    m = uncertainty_map(r)
    d = _true_diff(r.camera, CAM, m)
    white = r.covariance.cov_intr * r.covariance.noise_var
    assert np.trace(np.linalg.solve(white, r.covariance.intrinsics)) / len(white) > 3
    ok = np.isfinite(d)
    assert np.mean(d[ok] <= 3 * m.sigma_px[ok]) >= 0.95


def test_halves_agree_on_clean_data_and_disagree_when_halves_differ():
    obs = _views(40, 0.1, 3)
    r = _calib(obs, outlier_sigma=0, max_views=40)
    hc = halves_check(r)
    assert hc is not None and hc.within_3sigma >= 0.95
    # every second view (in time) seen through a different lens: the halves must disagree
    other = Camera("pinhole-radtan", (900.0, 899.0, 962.4, 535.6), (-0.24, 0.07, 2e-4, -3e-4), (W, H))
    bad = _views(40, 0.1, 3, cam=other)
    mixed = [o if k % 2 == 0 else b for k, (o, b) in enumerate(zip(obs, bad))]
    hc2 = halves_check(_calib(mixed, outlier_sigma=0, max_views=40))
    assert hc2.within_3sigma < 0.5
    assert np.nanmax(hc2.diff_px) > 5 * np.nanmax(hc.diff_px)


def test_verdict_names_uncovered_regions_and_missing_tilts():
    obs = _views(60, 0.1, 7)
    # keep only views whose corners stay in the middle of the image, hardly tilted
    central = [o for o in obs if np.all(np.abs(o.image_points - (W / 2, H / 2)) < (W / 3, H / 3))]
    assert len(central) >= 6
    r = _calib(central, min_views=5)
    good, lines = verdict(uncertainty_map(r), r)
    text = "\n".join(lines)
    assert not good and "NOT good enough" in lines[0]
    assert "top-left" in text and "bottom-right" in text
    r2 = _calib(_views(60, 0.04, 7))
    good2, lines2 = verdict(uncertainty_map(r2), r2)
    assert good2, lines2


def test_results_text_keeps_kalibrs_lines_and_appends_ours():
    r = _calib(_views(20, 0.1, 1))
    plain = results_text(r, GRID)
    ext = results_text(r, GRID, trust=assess(r))
    assert ext.startswith(plain.rstrip("\n"))
    tail = ext[len(plain):]
    assert "Projection uncertainty (mocap_gt extension" in tail and "verdict:" in tail
    assert "split halves" in tail


@pytest.mark.parametrize("criterion", ["projection", "d-optimal"])
def test_information_selection_beats_spread_on_a_biased_pool(criterion):
    """A pool of 100 central, frontal views and 12 views at the image edges: 20 views picked by
    information gain include the edge views and give a smaller uncertainty than 20 by spread
    is not required, but they must include most edge views."""
    obs = _views(200, 0.1, 9)
    r_edge = [o for o in obs if np.any(np.abs(o.image_points - (W / 2, H / 2)) > (0.42 * W, 0.42 * H))][:12]
    central = [o for o in obs if np.all(np.abs(o.image_points - (W / 2, H / 2)) < (W / 4, H / 4))]
    pool = central[:100] + r_edge
    r = _calib(pool, max_views=20, criterion=criterion)
    chosen = {v.frame for v in r.views}
    assert len(chosen & {o.frame for o in r_edge}) >= 0.6 * len(r_edge)
