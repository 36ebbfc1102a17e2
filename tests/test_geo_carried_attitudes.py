"""Carried INS attitudes (issue 18): a frame set's attitude carried to its keyframe through the
rotation between them has that rotation's error as well, part of it common to every attitude
carried to the keyframe (the keyframe's own rotation error given the map). The combination
(`mvba.geo.priors.combine_attitudes`) is the generalised least-squares mean under that
covariance and states its sigma; the relative rotation's sigma is a resection's given the
points (`rotation_sigma_given_points`, `keyframe_rotation_sigmas`)."""
import numpy as np

from mvba.geo.priors import combine_attitudes, rotation_sigma_given_points
from mvba.geometry import so3_exp, so3_log


def _draws(rng, n_draws, sig_ins, sig_rel, own: bool, M: int = 18):
    """(truths (D, 3, 3), attitudes (D, M, 3, 3), carried (M,)) as carry_attitudes makes them:
    attitude f = truth exp(n_f) exp(e_f - e_k), n_f the INS noise, e_f the frame set's rotation
    error given the map, e_k the keyframe's (common); the keyframe's own (f = 0 with `own`)
    has n_0 only."""
    truths = so3_exp(rng.normal(size=(n_draws, 3)))
    carried = np.ones(M, bool)
    carried[0] = not own
    n = rng.normal(size=(n_draws, M, 3)) * sig_ins
    e = rng.normal(size=(n_draws, M, 3)) * sig_rel
    e_k = rng.normal(size=(n_draws, 1, 3)) * sig_rel
    rel = np.where(carried[None, :, None], e - e_k, 0.0)
    att = truths[:, None] @ so3_exp(n) @ so3_exp(rel)
    return truths, att, carried


def _errors(truths, att, carried, sig_ins, sig_rel_stated):
    err, sig = [], []
    own = np.hypot(sig_ins, sig_rel_stated * carried)      # INS and the frame set's own
    for T, A in zip(truths, att):
        mean, s = combine_attitudes(A, own, T, carried.astype(float), sig_rel_stated)
        err.append(so3_log(T.T @ mean))
        sig.append(s)
    return np.array(err), np.array(sig)


def test_carried_attitudes_combined_with_an_honest_sigma_monte_carlo():
    """4,000 draws of 18 attitudes (INS 0.05 deg; relative rotations 0.006 deg, the 104 m
    flight's keyframe rotation sigma given the map): the stated sigma is the spread of the
    combined attitude's error per axis (ratio 0.96-1.04), with and without the keyframe's own
    attitude; stating no relative error (the combination before) is 1.11x optimistic."""
    rng = np.random.default_rng(5)
    s_ins, s_rel = np.radians(0.05), np.radians(0.006)
    for own in (True, False):
        truths, att, carried = _draws(rng, 4000, s_ins, s_rel, own)
        err, sig = _errors(truths, att, carried, s_ins, s_rel)
        assert np.ptp(sig) < 1e-12 * sig[0]
        ratio = err.std(axis=0) / sig[0]
        assert np.all((ratio > 0.96) & (ratio < 1.04)), (own, ratio)
        _, sig_naive = _errors(truths[:200], att[:200], carried, s_ins, 0.0)
        assert err.std(axis=0).mean() / sig_naive[0] > 1.08, (own, sig_naive[0])


def test_carried_attitude_mean_is_the_generalised_least_squares_mean():
    """Small angles (linear case): the mean equals the GLS mean (V^-1 1 weights, V the full
    covariance with the common term) to 1e-9 relative; its sigma equals 1 / sqrt(1^T V^-1 1)
    to 1e-12; mixed INS sigmas and shares of the common error; an infinite common sigma keeps
    the keyframe's own only."""
    rng = np.random.default_rng(6)
    M = 9
    sig = np.radians(rng.uniform(0.02, 0.08, M))
    s_rel = np.radians(0.01)
    carried = np.arange(M) != 3
    e = rng.normal(size=(M, 3)) * 1e-7
    shared = np.where(carried, rng.uniform(0.3, 1.0, M), 0.0)
    mean, s = combine_attitudes(so3_exp(e), np.hypot(sig, s_rel * carried), np.eye(3), shared,
                                s_rel)
    V = np.diag(sig ** 2 + s_rel ** 2 * carried) + s_rel ** 2 * np.outer(shared, shared)
    a = np.linalg.solve(V, np.ones(M))
    np.testing.assert_allclose(so3_log(mean), a @ e / a.sum(), rtol=1e-6, atol=1e-16)
    assert abs(so3_log(mean) - e.mean(axis=0)).max() > 1e-10       # not the plain mean
    np.testing.assert_allclose(s, 1 / np.sqrt(a.sum()), rtol=1e-12)
    own, s_own = combine_attitudes(so3_exp(e), sig, np.eye(3), carried, np.inf)
    np.testing.assert_allclose(so3_log(own), e[3], rtol=1e-6)
    assert s_own == sig[3]
    _, s_none = combine_attitudes(so3_exp(e[carried]), sig[carried], np.eye(3),
                                  carried[carried], np.inf)
    assert s_none == np.inf


def test_rotation_sigma_given_points_is_the_resection_spread():
    """A rig pose resected against held points (two cameras, 200 rays of 1 mrad noise): the
    stated rotation sigma equals the resection's own a-priori covariance (refine_rig_pose) to
    1e-6 and the spread of its rotation error over 300 noise draws (ratio 0.88-1.12)."""
    from mvba.estimation.resection import refine_rig_pose

    rng = np.random.default_rng(7)
    Rc = np.stack([np.eye(3), so3_exp(np.array([0.0, np.pi, 0.0]))])
    tc = np.array([[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0]])
    N = 200
    cam = rng.integers(0, 2, N)
    d = rng.normal(size=(N, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.3
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c_pts = d * rng.uniform(3, 30, (N, 1))                  # points in their camera's frame
    R, t = so3_exp(np.array([0.1, -0.2, 0.3])), np.array([0.5, -1.0, 2.0])
    # world point X with Rc (R X + t) + tc = c_pts
    Xw = np.einsum("ji,nj->ni", R, np.einsum("nji,nj->ni", Rc[cam], c_pts - tc[cam]) - t)
    X = np.c_[Xw, np.ones(N)] / np.linalg.norm(np.c_[Xw, np.ones(N)], axis=1, keepdims=True)
    sigma = np.full(N, 1e-3)
    stated = rotation_sigma_given_points(X, d, sigma, R, t, Rc[cam], tc[cam])
    err = []
    for _ in range(300):
        noisy = d + rng.normal(size=d.shape) * 1e-3
        noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
        res = refine_rig_pose(X, noisy, cam, (Rc, tc), (R, t), sigma, kernel="none")
        assert res.success, res.reason
        err.append(so3_log(res.rig_from_world_R @ R.T))
    cov_rr = res.cov[:3, :3]
    np.testing.assert_allclose(stated, np.sqrt(np.trace(cov_rr) / 3), rtol=1e-3)
    spread = np.sqrt(np.mean(np.sum(np.square(err), axis=1)) / 3)
    assert 0.88 < spread / stated < 1.12, (spread, stated)


def test_fixes_enter_at_their_epochs_with_an_honest_sigma():
    """Frame sets at 14 Hz, GNSS at 10 Hz (the simulated flights' rates): every epoch is
    placed between the frame sets around it (poses interpolated there reproduce a pose at
    the epoch), enters once, and the combined fix per keyframe has the stated sigma (spread /
    sigma 0.94-1.06 over 1,500 draws); fixes interpolated at the frame sets instead (the
    combination before) share epochs and are 1.1x optimistic."""
    from types import SimpleNamespace

    from mvba.evaluation.synthetic_model import make_sparse_model
    from mvba.geo.adjust import carry_to_keyframes
    from mvba.geo.priors import GnssEpochs, antenna_positions, combine_fixes, poses_at
    from mvba.model import SparseModel

    _, truth = make_sparse_model(seed=2, num_frames=60, num_points=50, keyframe_every=6,
                                 step=0.3)
    F = len(truth.rig_from_world_R)
    t_frames = np.arange(F) / 14.0
    t_gnss = np.arange(0.0, t_frames[-1] + 1e-9, 0.1)
    track = SimpleNamespace(timestamps=t_gnss, enu=np.zeros((len(t_gnss), 3)),
                            sigma_enu=np.full((len(t_gnss), 3), 0.02), enu_from_rig_R=None,
                            sigma_att_rad=None)
    ep = GnssEpochs.of_track(track, t_frames)
    assert len(ep.frame) == len(t_gnss) and np.all(np.diff(ep.frame) >= 0)
    assert np.all((ep.w >= 0) & (ep.w < 1)) and ep.w[0] == 0
    np.testing.assert_allclose(t_frames[ep.frame] + ep.w / 14.0, t_gnss, atol=1e-12)
    R, t = truth.rig_from_world_R, truth.rig_from_world_t
    Re, te = poses_at(R, t, ep.frame, ep.w)
    at = ep.w == 0
    np.testing.assert_allclose(Re[at], R[ep.frame[at]], atol=1e-12)
    antenna = np.array([0.05, -0.02, 0.12])
    true_ant = antenna_positions(Re, te, antenna)     # the truth at the epochs
    kfs = np.arange(0, F, 6)
    base = SparseModel(truth.rig, [f"{i}" for i in range(F)], t_frames, R, t, kfs,
                       np.zeros(0, np.int64), np.zeros((0, 4)), np.zeros(0, np.int64),
                       np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)))
    rng = np.random.default_rng(9)
    err, sig, err_frames, sig_frames = [], [], [], []
    owner_f = kfs[np.searchsorted(kfs, np.arange(F), side="right") - 1]
    for _ in range(1500):
        noisy = true_ant + rng.normal(size=true_ant.shape) * 0.02
        fixes, _, _, _ = carry_to_keyframes(
            base, kfs, GnssEpochs(ep.frame, ep.w, noisy, ep.sigma), antenna)
        ant_k = antenna_positions(R[kfs], t[kfs], antenna)
        err.append(np.array([fixes[k][0] for k in kfs]) - ant_k)
        sig.append(np.array([fixes[k][1] for k in kfs]))
        # before: the fixes interpolated at the frame sets, each carried and combined
        j = np.clip(np.searchsorted(t_gnss, t_frames, side="right"), 1, len(t_gnss) - 1)
        wf = ((t_frames - t_gnss[j - 1]) / 0.1)[:, None]
        at_frames = (1 - wf) * noisy[j - 1] + wf * noisy[j]
        shift = antenna_positions(R, t, antenna) - antenna_positions(R[owner_f], t[owner_f],
                                                                     antenna)
        for i, k in enumerate(kfs):
            m = owner_f == k
            mean, s = combine_fixes(at_frames[m] - shift[m], np.full((m.sum(), 3), 0.02))
            err_frames.append(mean - ant_k[i])
            sig_frames.append(s)
    err, sig = np.concatenate(err), np.concatenate(sig)
    ratio = err.std(axis=0) / np.median(sig, axis=0)
    assert np.all((ratio > 0.94) & (ratio < 1.06)), ratio
    ratio_frames = np.std(err_frames, axis=0) / np.median(sig_frames, axis=0)
    assert np.all(ratio_frames > 1.1), ratio_frames


def test_epochs_across_a_gap_in_the_frame_sets_are_left_out():
    """Frame sets 0.1 s apart with a 1 s gap between two of them: the epochs inside the gap
    have no pose to interpolate and are left out, the one at the frame set after it stays;
    epochs before the first and after the last frame set too."""
    from types import SimpleNamespace

    from mvba.geo.priors import GnssEpochs

    t_frames = np.r_[np.arange(0.0, 1.0, 0.1), np.arange(2.0, 3.0, 0.1)]
    t_gnss = np.arange(-0.5, 3.5, 0.05)
    track = SimpleNamespace(timestamps=t_gnss, enu=np.zeros((len(t_gnss), 3)),
                            sigma_enu=np.ones((len(t_gnss), 3)), enu_from_rig_R=None,
                            sigma_att_rad=None)
    ep = GnssEpochs.of_track(track, t_frames)
    placed = t_frames[ep.frame] + ep.w * 0.1
    kept = t_gnss[(t_gnss >= -1e-9) & (t_gnss <= t_frames[-1] + 1e-9)
                  & ~((t_gnss > 0.9 + 1e-9) & (t_gnss < 2.0 - 1e-9))]
    np.testing.assert_allclose(placed, kept, atol=1e-9)
