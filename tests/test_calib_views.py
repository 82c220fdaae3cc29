"""View measures and selection (calib/views.py) and the scan's time budget (calib/scan.py):
edge widths of blurred tag edges, blur from the target's motion, greedy information-gain
selection, coarse-to-fine order, stride doubling."""
from __future__ import annotations

import types

import cv2
import numpy as np
import pytest

from mocap_gt.calib.scan import _Budget, coarse_to_fine
from mocap_gt.calib.views import _side_width, edge_width, greedy_select, motion_blur_px, view_blur


def _edge_image(L: float, sigma: float = 0.6, angle_deg: float = 0.0) -> np.ndarray:
    """A vertical black/white edge (50 -> 200 grey) through (200, 200), Gaussian PSF ``sigma``,
    motion blur of L px along ``angle_deg`` (0 = across the edge)."""
    img = np.full((400, 400), 50, np.float32)
    img[:, 200:] = 200
    img = cv2.GaussianBlur(img, (0, 0), sigma)
    if L > 0:
        n = int(np.ceil(L)) * 2 + 3
        k = np.zeros((n, n), np.float32)
        a = np.radians(angle_deg)
        c = n // 2
        p0 = (c - 0.5 * L * np.cos(a), c - 0.5 * L * np.sin(a))
        p1 = (c + 0.5 * L * np.cos(a), c + 0.5 * L * np.sin(a))
        for t in np.linspace(0, 1, 200):
            x, y = p0[0] + t * (p1[0] - p0[0]), p0[1] + t * (p1[1] - p0[1])
            k[int(round(y)), int(round(x))] += 1
        img = cv2.filter2D(img, -1, k / k.sum())
    return np.clip(img, 0, 255).astype(np.uint8)


def test_side_width_grows_with_motion_across_the_edge_only():
    a, b = np.array([200.0, 300.0]), np.array([200.0, 100.0])
    w0, c0 = _side_width(_edge_image(0), a, b)
    assert 1.3 < w0 < 2.2 and 140 < c0 < 160
    w8, _ = _side_width(_edge_image(8), a, b)
    assert 5.5 < w8 < 7.5                       # 0.8 x 8 px, with the lens-limited width
    w8_along, _ = _side_width(_edge_image(8, angle_deg=90), a, b)
    assert abs(w8_along - w0) < 0.4             # motion along the edge does not widen it


def test_edge_width_of_a_view_takes_the_worse_direction():
    img = _edge_image(6)
    # a "tag" whose left side lies on the edge (sides 0/2 horizontal, 1/3 vertical)
    obs = types.SimpleNamespace(tag_corners_px={0: np.array([[200, 300], [200, 100], [0, 100],
                                                             [0, 300]], float)})
    w, c = edge_width(img, obs)
    assert w > 4.0 and c > 100
    assert np.isnan(edge_width(img, types.SimpleNamespace(tag_corners_px={}))[0])


def _obs(t, shift, n=20):
    pts = np.stack([np.linspace(100, 500, n), np.full(n, 300.0)], 1) + shift
    return types.SimpleNamespace(time_s=t, point_ids=np.arange(n), image_points=pts, n_points=n,
                                 edge_width_px=np.nan)


def test_motion_blur_from_neighbouring_frames_times_exposure():
    # target moving 600 px/s in x, examined every 0.1 s, exposure 1/120 s -> 5 px
    obs = [_obs(0.1 * k, (60.0 * k, 0.0)) for k in range(5)] + [_obs(3.0, (0.0, 0.0))]
    m = motion_blur_px(obs, 1 / 120)
    assert np.allclose(m[:5], 5.0, atol=1e-6)
    assert np.isnan(m[5])                       # no neighbour within 0.25 s
    b = view_blur(obs, 1 / 120)
    assert np.allclose(b["blur"][:5], 5.0)


def test_greedy_select_prefers_new_information_and_skips_near_duplicates():
    # two-parameter toy: 10 copies of a view informing parameter 0, one informing parameter 1
    I0, I1 = np.diag([1.0, 1e-4]), np.diag([1e-4, 1.0])
    info = np.array([I0] * 10 + [I1])
    for crit in ("projection", "d-optimal"):
        sel = greedy_select(info, 2, criterion=crit, M=np.eye(2))
        assert 10 in sel
    desc = np.zeros((11, 8))
    desc[10] = 1.0
    sel = greedy_select(info, 5, descriptors=desc, min_distance=0.01, M=np.eye(2))
    assert len(sel) == 2 and 10 in sel              # the copies of the first are duplicates
    w = np.ones(11)
    w[10] = 1e-6                                     # the informative view too blurred to count
    sel = greedy_select(info, 1, weight=w, M=np.eye(2))
    assert sel != [10]


def test_greedy_select_fill_takes_near_duplicates_only_after_the_distinct_views():
    # 10 copies of a view informing parameter 0 (near-duplicates of each other) and one view
    # informing parameter 1: without fill the copies count once; with fill they fill up to
    # max_views, the distinct view always among the picks, never more than max_views
    I0, I1 = np.diag([1.0, 1e-4]), np.diag([1e-4, 1.0])
    info = np.array([I0] * 10 + [I1])
    desc = np.zeros((11, 8))
    desc[10] = 1.0
    kw = dict(descriptors=desc, min_distance=0.01, M=np.eye(2))
    assert len(greedy_select(info, 5, **kw)) == 2
    for n in (2, 5, 11, 20):
        sel = greedy_select(info, n, fill=True, **kw)
        assert len(sel) == min(n, 11) and 10 in sel and len(set(sel)) == len(sel)
    # the distinct views come first: with two picks the fill has nothing to add
    assert greedy_select(info, 2, fill=True, **kw) == greedy_select(info, 2, **kw)


def test_coarse_to_fine_covers_the_range_evenly_at_every_prefix():
    order = coarse_to_fine(100)
    assert sorted(order) == list(range(100))
    for k in (4, 8, 16, 32):
        gaps = np.diff(sorted(order[:k]))
        assert gaps.max() <= 2 * 100 / k + 1


@pytest.mark.parametrize("per_frame,expect_step", [(0.001, 1), (0.05, 4)])
def test_budget_doubles_the_stride_when_the_rest_would_overrun(per_frame, expect_step):
    clock = [0.0]
    b = _Budget(10.0, 1, 1000, min_frames=50)
    b.clock = lambda: clock[0]
    b.t0 = 0.0
    kept = 0
    for i in range(1000):
        if b.keep(i):
            kept += 1
            b.done += 1
            clock[0] += per_frame
    assert b.step >= expect_step and kept >= 50     # never thinned below min_frames
    assert clock[0] <= 10.0 + 8 * per_frame
    slow = _Budget(1.0, 1, 1000, min_frames=50)      # far over budget: stops at the floor
    slow.done = 8
    slow.clock = lambda: 1e3
    slow.t0 = 0.0
    slow.keep(0)
    assert 1000 / slow.step >= 50 and 1000 / (2 * slow.step) < 50
    assert not slow.over() or slow.done >= 50
