"""The calibrating bundle adjustment of a camera rig on a planar board, in ray space.

Unknowns (left-perturbed on the manifold; tangent order rotation then translation):

- intrinsics of every camera (the model's `params`, COLMAP order; single entries can be fixed),
- ``cam_from_rig[c]`` for every camera except the reference (``R <- exp(omega) R``,
  ``t <- t + v``; the rig frame is the reference camera's frame),
- ``rig_from_board[t]`` for every time instant t at which some camera saw the board,
- with several boards (a calibration room: boards static relative to each other, or one rigid
  multi-board target), ``board0_from_board[b]`` for every board b > 0; ``rig_from_board[t]``
  is then the pose of board 0 (the room frame) and a corner X of board b is at
  ``board0_from_board[b] * X`` in it. One free pose per board instead of one per (board,
  instant) is what ties cameras that never see the same board at the same instant.

Observation: a board corner X (board frame) seen by camera c at instant t at pixel x. The
observed ray is ``u = unproject_c(x)`` (it moves with the intrinsics), the predicted direction
``d = cam_from_rig[c] * rig_from_board[t] * board0_from_board[b] * X`` (one board: the last
factor is the identity); the residual is docs/formats.md §1's 2-vector ``r = J(u)^T N(d)``
(reduced coordinates of the prediction in the tangent plane of the observed ray), divided by
the ray's angular standard deviation ``sigma_c(x)`` propagated from the pixel noise through the
camera model. Rays more than 90 degrees off the axis count like all others.

Jacobians are analytic and vectorised over observations. Through the intrinsics the residual
depends on u: differentiating project(u(theta), theta) = x gives
``du/dtheta = -J(u) (P_ray J(u))^-1 P_theta`` with P_ray, P_theta the model's pixel Jacobians at
u. The normal equations are solved with Levenberg-Marquardt, the per-instant board poses
eliminated by a Schur complement (block-diagonal 6x6), robust loss by iteratively re-weighting.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.sparse as sp

from mvba.calibration.poses import reduced_residual, skew_batch, tangent_basis
from mvba.cameras import CameraModel
from mvba.errors import EstimationError
from mvba.estimation.robust import squared_loss
from mvba.geometry import so3_exp

logger = logging.getLogger(__name__)


@dataclass
class Observations:
    """Board corners seen by the rig (flat arrays over N observations)."""
    camera: np.ndarray      # (N,) camera index
    view: np.ndarray        # (N,) index of the rig_from_board pose (time instant)
    obj: np.ndarray         # (N, 3) corner in the board frame (metres)
    pixel: np.ndarray       # (N, 2) measured pixel (mvba convention)
    board: np.ndarray | None = None   # (N,) board index (None: all on board 0)

    def __len__(self) -> int:
        return len(self.camera)

    def subset(self, mask: np.ndarray) -> "Observations":
        return Observations(self.camera[mask], self.view[mask], self.obj[mask], self.pixel[mask],
                            None if self.board is None else self.board[mask])

    def board_index(self) -> np.ndarray:
        """(N,) board of every observation (zeros without boards)."""
        return np.zeros(len(self.camera), int) if self.board is None else self.board


@dataclass
class RigState:
    """Current estimate: intrinsics, cam_from_rig (C), rig_from_board (T)."""
    cameras: list[CameraModel]
    cam_R: np.ndarray       # (C, 3, 3) cam_from_rig rotations
    cam_t: np.ndarray       # (C, 3)
    board_R: np.ndarray     # (T, 3, 3) rig_from_board rotations
    board_t: np.ndarray     # (T, 3)
    sub_R: np.ndarray | None = None   # (B, 3, 3) board0_from_board rotations (None: one board)
    sub_t: np.ndarray | None = None   # (B, 3) (metres); entry 0 is the identity

    def copy(self) -> "RigState":
        return RigState(list(self.cameras), self.cam_R.copy(), self.cam_t.copy(),
                        self.board_R.copy(), self.board_t.copy(),
                        None if self.sub_R is None else self.sub_R.copy(),
                        None if self.sub_t is None else self.sub_t.copy())

    def with_boards(self, board_R: np.ndarray, board_t: np.ndarray) -> "RigState":
        """The same intrinsics, cam_from_rig and board0_from_board with other per-instant poses."""
        return RigState(self.cameras, self.cam_R, self.cam_t, board_R, board_t, self.sub_R,
                        self.sub_t)

    def object_points(self, obs: Observations) -> np.ndarray:
        """Corners (N, 3) in the frame of board 0 (board0_from_board[b] * X)."""
        if self.sub_R is None or obs.board is None:
            return obs.obj
        b = obs.board
        return np.einsum("nij,nj->ni", self.sub_R[b], obs.obj) + self.sub_t[b]

    def predicted(self, obs: Observations) -> np.ndarray:
        """Predicted directions d (N, 3) in the camera frames (not normalised)."""
        X = self.object_points(obs)
        pr = np.einsum("nij,nj->ni", self.board_R[obs.view], X) + self.board_t[obs.view]
        return np.einsum("nij,nj->ni", self.cam_R[obs.camera], pr) + self.cam_t[obs.camera]


@dataclass
class Solution:
    """Result of `adjust`."""
    state: RigState
    cost: float                       # final robust cost (whitened, sum over observations)
    iterations: int
    converged: bool
    variance_factor: float            # a-posteriori sigma_0^2 (1 when pixel_sigma is right)
    robust_weight: np.ndarray         # (N,) final IRLS weight of each observation
    param_names: list[str] = field(default_factory=list)   # free global parameters
    covariance: np.ndarray | None = None                    # (G, G) of the free globals
    residual: np.ndarray | None = None                      # (N, 2) whitened ray residuals
    covariance_model: str = "white"                         # how `covariance` was computed
    covariance_white: np.ndarray | None = None              # (G, G) variance_factor (J^T W J)^-1


# ---------------------------------------------------------------------------- the problem
class CalibratingBA:
    """Levenberg-Marquardt on the ray residual; see the module docstring.

    `fixed[c]` is a bool mask over camera c's params (True = held constant); cameras listed in
    `fixed_poses` (and the `reference`) keep their cam_from_rig.
    """

    def __init__(self, obs: Observations, state: RigState, *, reference: int = 0,
                 pixel_sigma: np.ndarray | float = 0.5, fixed: list[np.ndarray] | None = None,
                 fixed_poses: tuple[int, ...] = (), loss: str = "huber",
                 loss_scale: float = 3.0, camera_names: list[str] | None = None,
                 weighting: str = "covariance", weight_derivative: bool = True,
                 covariance_model: str = "white") -> None:
        self.obs = obs
        if covariance_model not in ("white", "sandwich"):
            raise ValueError(f"covariance_model must be 'white' or 'sandwich', got "
                             f"{covariance_model!r}")
        self.covariance_model = covariance_model
        C = len(state.cameras)
        self.C, self.T = C, len(state.board_R)
        self.reference = reference
        self.sigma_px = np.broadcast_to(np.asarray(pixel_sigma, float), (C,)).copy()
        self.loss, self.loss_scale = loss, loss_scale
        if weighting not in ("covariance", "isotropic"):
            raise ValueError(f"weighting must be 'covariance' or 'isotropic', got {weighting!r}")
        self.weighting = weighting
        # False drops dL/dtheta r from the Jacobian (cheaper, slightly biased fixed point):
        # good enough for initial estimates that a full adjustment refines
        self.weight_derivative = weight_derivative
        self.names = camera_names or [f"cam{c}" for c in range(C)]
        self.fixed = fixed or [np.zeros(cam.num_params, bool) for cam in state.cameras]
        self.by_cam = [np.flatnonzero(obs.camera == c) for c in range(C)]
        # column layout: [intrinsics of each camera | cam poses] then 6 per board pose
        col = 0
        self.intr_cols = []
        self.param_names = []
        for c, cam in enumerate(state.cameras):
            free = np.flatnonzero(~self.fixed[c])
            self.intr_cols.append((free, col + np.arange(len(free))))
            self.param_names += [f"{self.names[c]}.{cam.param_names[i]}" for i in free]
            col += len(free)
        self.pose_col = np.full(C, -1)
        for c in range(C):
            if c != reference and c not in fixed_poses:
                self.pose_col[c] = col
                self.param_names += [f"{self.names[c]}.cam_from_rig.{k}" for k in
                                     ("rx", "ry", "rz", "tx", "ty", "tz")]
                col += 6
        # board0_from_board of every board but board 0 (left perturbation in the board-0 frame)
        B = 0 if state.sub_R is None else len(state.sub_R)
        self.sub_col = np.full(max(B, 1), -1)
        for b in range(1, B):
            self.sub_col[b] = col
            self.param_names += [f"board{b}.board0_from_board.{k}" for k in
                                 ("rx", "ry", "rz", "tx", "ty", "tz")]
            col += 6
        if B > 1:
            seen_b = np.bincount(obs.board_index(), minlength=B)
            if np.any(seen_b == 0):
                raise EstimationError("internal: a board has no observation")
        self.G = col
        self.n_params = self.G + 6 * self.T
        seen = np.bincount(obs.view, minlength=self.T)
        if np.any(seen == 0):
            raise EstimationError("internal: a board pose has no observation")

    # ------------------------------------------------------------------ evaluation
    def _weights(self, cam: CameraModel, u: np.ndarray, c: int,
                 P: np.ndarray | None = None, B: np.ndarray | None = None) -> np.ndarray:
        """Whitening L (n, 2, 2) of the reduced ray residual at observed rays u (n, 3).

        covariance: L = P_ray J(u) / pixel_sigma, the inverse square root of the ray's 2x2
        covariance sigma_px^2 (A^T A)^-1 (A = P_ray J(u)), so L r = P_ray N(d) / sigma_px;
        isotropic: L = I / sigma_ray with `CameraModel.ray_sigma`'s scalar
        sigma_px sqrt(|P|_F^2 / (2 det(P P^T))). P (the model's d_pixel_d_ray at u) and B (the
        tangent basis at u) are computed unless given.
        """
        if P is None:
            _, _, P, _ = cam.project_with_jacobians(u)
        if self.weighting == "covariance":
            return (P @ (tangent_basis(u) if B is None else B)) / self.sigma_px[c]
        PPt = P @ np.swapaxes(P, 1, 2)
        det = PPt[:, 0, 0] * PPt[:, 1, 1] - PPt[:, 0, 1] * PPt[:, 1, 0]
        unit = np.sqrt(np.einsum("nij,nij->n", P, P) / (2.0 * det))
        return np.eye(2)[None] / (self.sigma_px[c] * unit)[:, None, None]

    def residuals(self, state: RigState) -> np.ndarray:
        """Whitened residuals (N, 2); non-finite rows mark an unusable state."""
        obs = self.obs
        d = state.predicted(obs)
        out = np.empty((len(obs), 2))
        for c, idx in enumerate(self.by_cam):
            if len(idx):
                cam = state.cameras[c]
                u = cam.unproject(obs.pixel[idx])
                r, _, _ = reduced_residual(u, d[idx], jacobians=False)
                out[idx] = np.einsum("nij,nj->ni", self._weights(cam, u, c), r)
        return out

    def linearize(self, state: RigState):
        """Whitened residuals r (N, 2), the global-parameter Jacobian as COO pieces and the
        board-pose Jacobian blocks (N, 2, 6)."""
        obs = self.obs
        N = len(obs)
        X = state.object_points(obs)                                         # board-0 frame
        pr = np.einsum("nij,nj->ni", state.board_R[obs.view], X)             # R_t X
        prr = pr + state.board_t[obs.view]                                    # rig frame
        Rc = state.cam_R[obs.camera]
        d = np.einsum("nij,nj->ni", Rc, prr) + state.cam_t[obs.camera]
        rw = np.empty((N, 2))
        Ld = np.empty((N, 2, 3))                  # L dr/dd
        rows, cols, vals = [], [], []
        row0 = 2 * np.arange(N)
        for c, idx in enumerate(self.by_cam):
            if not len(idx):
                continue
            cam = state.cameras[c]
            x = obs.pixel[idx]
            u = cam.unproject(x)
            r, dr_dd, dr_du = reduced_residual(u, d[idx])
            _, _, P_ray, P_th = cam.project_with_jacobians(u)
            B = tangent_basis(u)
            A = P_ray @ B                                                    # (n, 2, 2)
            L = self._weights(cam, u, c, P_ray, B)
            rw[idx] = np.einsum("nij,nj->ni", L, r)
            Ld[idx] = L @ dr_dd
            free, fcols = self.intr_cols[c]
            if not len(free):
                continue
            # d(L r)/dtheta = L dr/du du/dtheta + dL/dtheta r; du/dtheta from
            # project(u(theta), theta) = x: du/dtheta = -J (P_ray J)^-1 P_theta (analytic).
            du_dth = -B @ np.linalg.solve(A, P_th[:, :, free])              # (n, 3, p)
            Ji = L @ (dr_du @ du_dth)                                        # (n, 2, p)
            if not self.weight_derivative:
                self._append_block(rows, cols, vals, row0[idx], fcols, Ji)
                continue
            self._add_weight_derivative(Ji, cam, c, u, du_dth, free, L, r)
            self._append_block(rows, cols, vals, row0[idx], fcols, Ji)
        # cam_from_rig (left perturbation in the camera frame)
        has_pose = self.pose_col[obs.camera] >= 0
        if np.any(has_pose):
            sel = np.flatnonzero(has_pose)
            Jc = np.concatenate([-Ld[sel] @ skew_batch(d[sel] - state.cam_t[obs.camera[sel]]),
                                 Ld[sel]], axis=2)                          # (n, 2, 6)
            rr = np.repeat(row0[sel][:, None, None] + np.arange(2)[None, :, None], 6, 2)
            cc = self.pose_col[obs.camera[sel]][:, None, None] + np.arange(6)[None, None, :]
            rows.append(rr.ravel())
            cols.append(np.broadcast_to(cc, rr.shape).ravel())
            vals.append(Jc.ravel())
        # rig_from_board (left perturbation in the rig frame)
        dr_dp = Ld @ Rc                                                      # (N, 2, 3)
        Jb = np.concatenate([-dr_dp @ skew_batch(pr), dr_dp], axis=2)        # (N, 2, 6)
        # board0_from_board[b] (left perturbation in the board-0 frame): dX = -[S X]x w + v
        bidx = obs.board_index()
        has_sub = self.sub_col[bidx] >= 0 if obs.board is not None else np.zeros(N, bool)
        if np.any(has_sub):
            sel = np.flatnonzero(has_sub)
            dr_dX = dr_dp[sel] @ state.board_R[obs.view[sel]]                # (n, 2, 3)
            Xs = X[sel] - state.sub_t[bidx[sel]]                             # S_b X (rotated)
            Js = np.concatenate([-dr_dX @ skew_batch(Xs), dr_dX], axis=2)    # (n, 2, 6)
            rr = np.repeat(row0[sel][:, None, None] + np.arange(2)[None, :, None], 6, 2)
            cc = self.sub_col[bidx[sel]][:, None, None] + np.arange(6)[None, None, :]
            rows.append(rr.ravel())
            cols.append(np.broadcast_to(cc, rr.shape).ravel())
            vals.append(Js.ravel())
        return rw, rows, cols, vals, Jb

    def _add_weight_derivative(self, Ji, cam, c, u, du_dth, free, L, r) -> None:
        """Ji (n, 2, p) += dL/dtheta r for the free intrinsics of camera c. The model has no
        second derivatives: central differences, h = 1e-6 relative, with u (n, 3) moved along
        its analytic du/dtheta (n, 3, p) (the O(h^2) error of that cancels in the central
        difference); one-sided at a border of the domain."""
        p0 = np.array(cam.params, float)
        for j, k in enumerate(free):
            h = 1e-6 * max(abs(p0[k]), 1.0)
            Lpm = []
            for sgn in (1.0, -1.0):
                p1 = p0.copy()
                p1[k] += sgn * h
                try:
                    cam1 = cam.with_params(p1)
                except ValueError:
                    Lpm.append(None)
                    continue
                u1 = u + sgn * h * du_dth[:, :, j]
                u1 /= np.linalg.norm(u1, axis=1, keepdims=True)
                Lpm.append(self._weights(cam1, u1, c))
            if Lpm[0] is not None and Lpm[1] is not None:
                dL = (Lpm[0] - Lpm[1]) / (2 * h)
            elif Lpm[0] is not None:
                dL = (Lpm[0] - L) / h
            else:
                dL = (L - Lpm[1]) / h
            Ji[:, :, j] += np.einsum("nij,nj->ni", dL, r)

    @staticmethod
    def _append_block(rows, cols, vals, row0, fcols, J):
        """COO entries of J (n, 2, p) at rows row0 + (0, 1) and columns fcols (p,)."""
        rr = np.repeat(row0[:, None, None] + np.arange(2)[None, :, None], len(fcols), 2)
        rows.append(rr.ravel())
        cols.append(np.broadcast_to(fcols[None, None, :], rr.shape).ravel())
        vals.append(J.ravel())

    # ------------------------------------------------------------------ normal equations
    def _normal_equations(self, r, rows, cols, vals, Jb, w):
        N = len(r)
        sw = np.sqrt(w)
        if rows:
            rr = np.concatenate(rows)
            Jg = sp.csr_matrix((np.concatenate(vals) * sw[rr // 2], (rr, np.concatenate(cols))),
                               shape=(2 * N, self.G))
        else:
            Jg = sp.csr_matrix((2 * N, self.G))
        rw = (r * sw[:, None]).ravel()
        Jbw = Jb * sw[:, None, None]
        view = self.obs.view
        Jb_sp = sp.csr_matrix(
            (Jbw.ravel(), (np.repeat(np.arange(2 * N), 6),
                           (6 * np.repeat(view, 2)[:, None] + np.arange(6)).ravel())),
            shape=(2 * N, 6 * self.T))
        Hgg = (Jg.T @ Jg).toarray()
        Hgb = (Jg.T @ Jb_sp).tocsr()
        D = np.zeros((self.T, 6, 6))
        np.add.at(D, view, np.einsum("nki,nkj->nij", Jbw, Jbw))
        gg = Jg.T @ rw
        gb = np.zeros((self.T, 6))
        np.add.at(gb, view, np.einsum("nki,nk->ni", Jbw, r * sw[:, None]))
        return Hgg, Hgb, D, gg, gb

    def _solve(self, Hgg, Hgb, D, gg, gb, lam):
        T = self.T
        Dl = D + lam * (np.eye(6) * np.maximum(np.diagonal(D, axis1=1, axis2=2), 1e-9)[:, :, None]
                        ) if lam > 0 else D
        Dinv = np.linalg.inv(Dl)
        Dinv_sp = sp.bsr_matrix((Dinv, np.arange(T), np.arange(T + 1)), shape=(6 * T, 6 * T))
        Hl = Hgg + lam * np.diag(np.maximum(np.diag(Hgg), 1e-9)) if lam > 0 else Hgg
        if self.G:
            HD = (Hgb @ Dinv_sp)
            S = Hl - (HD @ Hgb.T).toarray()
            rhs = -(gg - HD @ gb.ravel())
            try:
                cf = scipy.linalg.cho_factor(S, check_finite=False)
                dg = scipy.linalg.cho_solve(cf, rhs, check_finite=False)
            except (np.linalg.LinAlgError, ValueError):
                dg = np.linalg.lstsq(S, rhs, rcond=None)[0]
            rb = -gb.ravel() - Hgb.T @ dg
        else:
            dg = np.zeros(0)
            rb = -gb.ravel()
        db = np.einsum("tij,tj->ti", Dinv, rb.reshape(T, 6))
        return dg, db

    def _apply(self, state: RigState, dg: np.ndarray, db: np.ndarray) -> RigState | None:
        new = state.copy()
        try:
            for c, (free, fcols) in enumerate(self.intr_cols):
                if len(free):
                    p = np.array(state.cameras[c].params, float)
                    p[free] += dg[fcols]
                    new.cameras[c] = state.cameras[c].with_params(p)
        except ValueError:       # step left the model's parameter domain (e.g. EUCM alpha > 1)
            return None
        for c in range(self.C):
            k = self.pose_col[c]
            if k >= 0:
                new.cam_R[c] = so3_exp(dg[k:k + 3]) @ state.cam_R[c]
                new.cam_t[c] = state.cam_t[c] + dg[k + 3:k + 6]
        for b, k in enumerate(self.sub_col):
            if k >= 0:
                new.sub_R[b] = so3_exp(dg[k:k + 3]) @ state.sub_R[b]
                new.sub_t[b] = state.sub_t[b] + dg[k + 3:k + 6]
        new.board_R = so3_exp(db[:, :3]) @ state.board_R
        new.board_t = state.board_t + db[:, 3:]
        return new

    def robust_threshold(self, state: RigState) -> float:
        """Kernel width: loss_scale x a robust std of the whitened residual norms (the median of
        a 2-D Gaussian's norm is 1.1774 sigma), at least loss_scale."""
        if self.loss == "none":
            return math.inf
        r = self.residuals(state)
        nrm = np.linalg.norm(r, axis=1)
        s = np.median(nrm[np.isfinite(nrm)]) / 1.1774 if np.any(np.isfinite(nrm)) else 1.0
        return self.loss_scale * max(s, 1.0)

    # ------------------------------------------------------------------ LM
    def adjust(self, state: RigState, *, max_iterations: int = 100, tolerance: float = 1e-10,
               covariance: bool = False, threshold: float | None = None,
               callback=None) -> Solution:
        """Minimise the robust ray cost from `state`; optionally the covariance of the globals."""
        c = self.robust_threshold(state) if threshold is None else threshold

        def cost_of(st):
            r = self.residuals(st)
            s = np.sum(r * r, axis=1)
            if not np.all(np.isfinite(s)):
                return math.inf
            return float(np.sum(squared_loss(s, self.loss, c)[0]))

        cost = cost_of(state)
        if not math.isfinite(cost):
            raise EstimationError("the initial rig estimate gives non-finite residuals")
        lam, nu = 1e-4, 2.0
        it, converged, small = 0, False, 0
        for it in range(1, max_iterations + 1):
            r, rows, cols, vals, Jb = self.linearize(state)
            s = np.sum(r * r, axis=1)
            _, w = squared_loss(s, self.loss, c)
            Hgg, Hgb, D, gg, gb = self._normal_equations(r, rows, cols, vals, Jb, w)
            accepted = False
            for _ in range(30):
                dg, db = self._solve(Hgg, Hgb, D, gg, gb, lam)
                new = self._apply(state, dg, db)
                new_cost = cost_of(new) if new is not None else math.inf
                # predicted decrease of the (re-weighted) quadratic model
                g_dot = float(gg @ dg + np.sum(gb * db))
                Hd = Hgg @ dg + Hgb @ db.ravel()
                Dd = np.einsum("tij,tj->ti", D, db)
                quad = float(dg @ Hd + np.sum(db * (Dd + (Hgb.T @ dg).reshape(-1, 6))))
                pred = -(2 * g_dot + quad)
                actual = cost - new_cost
                if new is not None and math.isfinite(new_cost) and actual > 0 and pred > 0:
                    rho = actual / pred
                    lam *= max(1 / 3, 1 - (2 * rho - 1) ** 3)
                    nu = 2.0
                    accepted = True
                    break
                lam *= nu
                nu *= 2.0
                if lam > 1e12:
                    break
            if not accepted:
                converged = True      # no decrease possible: at a minimum (to rounding)
                break
            rel = (cost - new_cost) / max(cost, 1e-300)
            state, cost = new, new_cost
            if callback is not None:
                callback(it, cost)
            step = max(np.max(np.abs(dg)) if len(dg) else 0.0, np.max(np.abs(db)))
            small = small + 1 if (rel < tolerance or step < 1e-12) else 0
            if small >= 2:
                converged = True
                break
        r, rows, cols, vals, Jb = self.linearize(state)
        s = np.sum(r * r, axis=1)
        _, w = squared_loss(s, self.loss, c)
        dof = max(2 * len(self.obs) - self.n_params, 1)
        var = float(np.sum(w * s) / dof)
        sol = Solution(state, cost, it, converged, var, w, list(self.param_names), residual=r)
        if covariance:
            Hgg, Hgb, D, gg, gb = self._normal_equations(r, rows, cols, vals, Jb, w)
            S_inv = self._global_inverse(Hgg, Hgb, D)
            sol.covariance_white = var * S_inv
            sol.covariance, sol.covariance_model = sol.covariance_white, "white"
            if self.covariance_model == "sandwich" and self.G:
                sol.covariance = self._sandwich(r, rows, cols, vals, Jb, w, Hgb, D, S_inv)
                sol.covariance_model = "sandwich"
        return sol

    def _sandwich(self, r, rows, cols, vals, Jb, w, Hgb, D, S_inv) -> np.ndarray:
        """Heteroscedasticity-consistent covariance of the globals (HC2, per observation):
        ``S^-1 (sum_i Jr_i^T psi_i psi_i^T Jr_i) S^-1`` with ``psi_i = (I - h_i)^-1/2 w_i r_i``
        the robust residual scaled by its 2x2 leverage block ``h_i``, and ``Jr_i = Jg_i -
        Jb_i D_t^-1 Hbg_t`` the observation's global Jacobian with its board pose eliminated
        (``S`` the Schur complement, ``S_inv`` its inverse). Unlike ``sigma0^2 S^-1`` it does
        not assume one noise level for every corner: corners whose errors are larger than
        the average where they weigh most make it wider (docs/calibration.md)."""
        N, T, G = len(r), self.T, self.G
        rr = np.concatenate(rows) if rows else np.zeros(0, int)
        Jg = sp.csr_matrix((np.concatenate(vals) if rows else np.zeros(0),
                            (rr, np.concatenate(cols) if rows else np.zeros(0, int))),
                           shape=(2 * N, G)).toarray().reshape(N, 2, G)
        D_inv = np.linalg.pinv(D)                                           # (T, 6, 6)
        E = D_inv @ Hgb.T.toarray().reshape(T, 6, G)                        # D^-1 Hbg
        view = self.obs.view
        Jr = Jg - Jb @ E[view]                                              # (N, 2, G)
        h = (np.einsum("nip,njp->nij", Jr @ S_inv, Jr)
             + np.einsum("nip,njp->nij", Jb @ D_inv[view], Jb)) * w[:, None, None]
        ev, U = np.linalg.eigh(np.eye(2)[None] - 0.5 * (h + np.swapaxes(h, 1, 2)))
        scale = np.einsum("nij,nj,nkj->nik", U, 1.0 / np.sqrt(np.clip(ev, 1e-3, None)), U)
        psi = np.einsum("nij,nj->ni", scale, w[:, None] * r)
        phi = np.einsum("nip,ni->np", Jr, psi)                              # (N, G)
        cov = S_inv @ (phi.T @ phi) @ S_inv
        return 0.5 * (cov + cov.T)

    def _global_inverse(self, Hgg, Hgb, D) -> np.ndarray:
        """(J^T W J)^-1 restricted to the global parameters: the inverse Schur complement."""
        if not self.G:
            return np.zeros((0, 0))
        Dinv = np.linalg.pinv(D)
        Dinv_sp = sp.bsr_matrix((Dinv, np.arange(self.T), np.arange(self.T + 1)),
                                shape=(6 * self.T, 6 * self.T))
        S = Hgg - (Hgb @ Dinv_sp @ Hgb.T).toarray()
        S = 0.5 * (S + S.T)
        # scale to unit diagonal for a well-conditioned inverse
        dscale = 1.0 / np.sqrt(np.maximum(np.diag(S), 1e-300))
        Sn = S * dscale[:, None] * dscale[None, :]
        evals, evecs = np.linalg.eigh(Sn)
        tiny = evals < 1e-12 * max(evals.max(), 1e-300)
        inv_e = np.where(tiny, np.inf, 1.0 / np.where(tiny, 1.0, evals))
        if np.any(tiny):
            logger.warning("%d parameter combinations are not determined by the data",
                           int(tiny.sum()))
            inv_e = np.where(tiny, 0.0, inv_e)
        cov = (evecs * inv_e) @ evecs.T
        return cov * dscale[:, None] * dscale[None, :]


def pixel_residuals(state: RigState, obs: Observations) -> np.ndarray:
    """(N, 2) projected prediction minus measured pixel (pixels), per observation."""
    d = state.predicted(obs)
    out = np.empty((len(obs), 2))
    for c, cam in enumerate(state.cameras):
        idx = np.flatnonzero(obs.camera == c)
        if len(idx):
            px, _ = cam.project(d[idx])
            out[idx] = px - obs.pixel[idx]
    return out
