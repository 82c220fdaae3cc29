"""Flat-board helpers of the rig self-calibration (:mod:`.rigcal`): the printed-sheet layout
prior and the screening of bad tag detections (docs/decisions/planar_gauge.md).

A printed board is one sheet: its tags sit where the printer put them, i.e. on the nominal
layout scaled per axis (the printer's scale error), turned and shifted as a whole. Per-tag
departures from that are the paper's and the printer's local distortion. The prior adds, per
tag, three residuals: the tag's centre against the scaled nominal layout (2, in the board
plane) and its turn against the layout's (1), divided by ``sigma_mm`` / ``sigma_deg`` and
expressed in px (times the corners' robust standard deviation), so that the bundle's robust
(Huber) loss treats them like corner residuals: a tag within about three sigmas of the print
is held to it; a tag glued further off pays a linear cost whose pull is bounded (it keeps its
own position to within sigma_data^2 / sigma_prior of the data's). Five extra unknowns: the
layout's turn [rad], shift (2) [m] and per-axis scale - 1 (2), in the plane frame (the
nominal frame of the reference tag).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from scipy.optimize import least_squares

from ..core import geometry as geo

N_GLOBAL = 5    # layout turn [rad], shift x, y [m], scale - 1 along x, y
RELEASE_SIGMAS = 5.0   # a departure from the print within this many of the data's own standard deviations is noise


@dataclass(frozen=True)
class PrintPrior:
    """Per linked tag (T,): nominal centre in the plane frame c (T, 2) [m], in-plane angle of
    the tag's x axis phi (T,) [rad], bundle column tcol (T,) (-1: held); weights [px / m] of
    the centre and [px / rad] of the turn residuals (0: the prior is off)."""

    ids: tuple[int, ...]
    c: np.ndarray
    phi: np.ndarray
    tcol: np.ndarray
    on: np.ndarray              # (T,) bool: the tag is held to the print (False: released)
    w_shift: float = 0.0
    w_turn: float = 0.0

    def weighted(self, sigma_px: float, sigma_mm: float, sigma_deg: float) -> "PrintPrior":
        """The prior with the corners' robust standard deviation sigma_px [px] per sigma."""
        return replace(self, w_shift=sigma_px / (sigma_mm * 1e-3), w_turn=sigma_px / np.radians(sigma_deg))

    def departures(self, six: np.ndarray, g: np.ndarray) -> np.ndarray:
        """(T, 2): each tag's centre distance [m] and turn [rad] from the layout g."""
        r = replace(self, w_shift=1.0, w_turn=1.0).residuals(six, g).reshape(-1, 3)
        return np.stack([np.hypot(r[:, 0], r[:, 1]), np.abs(r[:, 2])], 1)

    def released(self, six: np.ndarray, release_mm: float, release_deg: float,
                 std: np.ndarray | None = None, rounds: int = 5) -> tuple["PrintPrior", np.ndarray]:
        """(the prior with the tags off the print released, the layout's unknowns g (5,)).
        A tag whose data-only pose six departs from the layout fitted to the tags still held
        by more than release_mm / release_deg, and by more than RELEASE_SIGMAS of its own
        standard deviations std (T, 2) [m, rad] (None: 0) from the data, was not put there by
        the printer (glued on, or the sheet is not one print): it is released; repeated until
        no tag changes."""
        p = replace(self, on=np.ones(len(self.c), bool))
        lim = np.array([release_mm * 1e-3, np.radians(release_deg)])
        if std is not None:
            lim = np.maximum(lim, RELEASE_SIGMAS * std)
        for _ in range(rounds):
            g = p.fit(six)
            on = np.all(self.departures(six, g) <= lim, 1)
            if np.array_equal(on, p.on) or on.sum() < 3:
                return replace(p, on=on), g
            p = replace(p, on=on)
        return p, p.fit(six)

    def residuals(self, six: np.ndarray, g: np.ndarray) -> np.ndarray:
        """(3 T,) [px]: per tag the centre (2) and turn (1) against the scaled nominal layout.
        six (n_t, 6): the bundle's tag corrections (rotation vector, translation, tag frame);
        g (5,): the global unknowns (:data:`N_GLOBAL`)."""
        m = self.tcol >= 0
        turn = np.zeros(len(self.c))
        d = np.zeros((len(self.c), 2))
        turn[m] = six[self.tcol[m], 2]
        d[m] = six[self.tcol[m], 3:5]
        cp, sp = np.cos(self.phi), np.sin(self.phi)
        centre = self.c + np.stack([cp * d[:, 0] - sp * d[:, 1], sp * d[:, 0] + cp * d[:, 1]], 1)
        ct, st = np.cos(g[0]), np.sin(g[0])
        s = self.c * (1.0 + g[3:5])
        ideal = np.stack([ct * s[:, 0] - st * s[:, 1], st * s[:, 0] + ct * s[:, 1]], 1) + g[1:3]
        r = np.hstack([(centre - ideal) * self.w_shift, ((turn - g[0]) * self.w_turn)[:, None]])
        return (r * self.on[:, None]).ravel()

    def fit(self, six: np.ndarray) -> np.ndarray:
        """(5,) the global unknowns that best fit the tags' corrections six (n_t, 6) (the
        starting point of the prior's pass: far from it the prior's residuals would sit in
        the robust loss's linear zone, where its pull is bounded, and the pass end early)."""
        unit = replace(self, w_shift=1.0, w_turn=0.1)   # 0.1 m per rad
        return least_squares(lambda g: unit.residuals(six, g), np.zeros(N_GLOBAL), method="lm").x


def tag_std(jac, k_t: int, tcol: np.ndarray, sigma_px: float) -> np.ndarray:
    """(T, 2) standard deviations of each tag's shift (largest axis) [m] and turn [rad] from
    the bundle's Jacobian jac (sparse, residuals [px] by unknowns, tags first: k_t = 3 per
    tag, turn then shift) and the corners' standard deviation sigma_px [px]. Gauss-Newton
    covariance, frames marginalised. A held tag (tcol -1) gets the largest of the others' (its
    departure from the layout through them is their noise seen from it)."""
    N = jac.T @ jac
    C = np.linalg.pinv(N.toarray() if hasattr(N, "toarray") else np.asarray(N)) * sigma_px ** 2
    out = np.zeros((len(tcol), 2))
    for j, col in enumerate(tcol):
        if col >= 0:
            k = k_t * col
            out[j] = np.sqrt(np.linalg.eigvalsh(C[k + 1:k + 3, k + 1:k + 3]).max()), np.sqrt(C[k, k])
    out[tcol < 0] = out.max(0)
    return out


def print_prior(tags: dict, linked: set, tag_col: dict, reference: int) -> PrintPrior:
    """The (unweighted) prior of the linked tags {id: rig.RigTag} of a planar rig; tag_col:
    id -> bundle column of the free tags; plane frame: the reference tag's nominal frame."""
    inv = geo.invert(tags[reference].T_cube_tag)
    ids = sorted(linked)
    T = [inv @ tags[i].T_cube_tag for i in ids]
    return PrintPrior(tuple(ids), np.array([t[:2, 3] for t in T]),
                      np.array([np.arctan2(t[1, 0], t[0, 0]) for t in T]),
                      np.array([tag_col.get(i, -1) for i in ids]), np.ones(len(ids), bool))


def huber_then_plain(n: int):
    """A least_squares loss: Huber on the first n residuals (the corners), plain on the rest
    (z: squared residuals over f_scale^2; returns rho, rho', rho'' (3, len(z)))."""
    def loss(z):
        out = np.empty((3, len(z)))
        out[0], out[1], out[2] = z, 1.0, 0.0
        c = z[:n]
        big = c > 1.0
        sq = np.sqrt(np.where(big, c, 1.0))
        out[0, :n] = np.where(big, 2.0 * sq - 1.0, c)
        out[1, :n] = np.where(big, 1.0 / sq, 1.0)
        out[2, :n] = np.where(big, -0.5 / (sq * np.where(big, c, 1.0)), 0.0)
        return out
    return loss
