"""The rigid GNSS alignments from the poses interpolated at the GNSS epochs (issue 18).

`mvba georeference`, the segments' join and the incremental solver's move into ENU align the
antenna path to the fixes (`mvba.geo.segments.epoch_poses` + `align_poses`): every epoch is
placed between the two registered frame sets around it, the poses are interpolated to it, and
each fix (and INS attitude) enters once, at its own epoch. Before, the fixes were interpolated
at every frame set (`GnssTrack.at` / `attitude_at`): at 14 Hz frame sets and 10 Hz fixes each
fix counted ~1.4 times (the alignment's stated rotation sigma 1.2-1.3x optimistic) and an
outlier epoch leaked into the frame sets next to it below the rejection threshold. Here both on
the same synthetic data, over many draws, against the known enu_from_map.
"""
import numpy as np
import pytest

from mvba.geo.frames import LocalTangentFrame
from mvba.geo.gnss import GnssTrack
from mvba.geo.priors import align_to_gnss, align_to_gnss_ins, antenna_positions
from mvba.geo.segments import SegmentPoses, align_poses, align_segment, epoch_poses
from mvba.geometry import so3_exp, so3_log

ANTENNA = np.array([0.05, -0.02, 0.12])
FRAME = LocalTangentFrame(48.137, 11.575, 520.0)


def _truth(t):
    """world (= ENU) from rig of a curved, climbing 20 s path (radii 25 / 15 m, ~4 m/s):
    rotations (N, 3, 3), centres (N, 3)."""
    w = 2 * np.pi / 40.0
    z = np.zeros_like(t)
    c = np.c_[25 * np.cos(w * t), 15 * np.sin(w * t), 30 + 3 * np.sin(2 * w * t)]
    R = (so3_exp(np.c_[z, z, w * t + np.pi / 2]) @ so3_exp(np.c_[z, 0.04 * np.cos(2 * w * t), z])
         @ so3_exp(np.c_[0.05 * np.sin(3 * w * t), z, z]))
    return R, c


def _case(rng, outlier_share: float, ins: bool, frame_hz=14.0, fix_hz=10.0, seconds=20.0):
    """Frame-set poses in a random map frame (noise 3 mm / 1e-4 rad per frame set) at
    `frame_hz`, and fixes of the true antenna (2 / 2 / 4 cm; INS 0.05 deg) at `fix_hz` with a
    random phase, running 0.3 s beyond both ends; `outlier_share` of the epochs inside get
    1-5 m (and with `ins` 2-10 deg attitude) outliers. Returns a dict with the track, the
    same track without the outliers, the map poses and the true enu_from_map."""
    tf = 100.0 + np.arange(int(seconds * frame_hz)) / frame_hz
    tg = 99.7 + rng.uniform(0, 1 / fix_hz) + np.arange(int((seconds + 0.6) * fix_hz)) / fix_hz
    Rw, c = _truth(tf)
    map_R, map_t = so3_exp(rng.normal(size=3)), rng.normal(scale=50, size=3)   # map_from_enu
    Rw_m = so3_exp(rng.normal(size=(len(tf), 3)) * 1e-4) @ (map_R @ Rw)
    c_m = c @ map_R.T + map_t + rng.normal(size=c.shape) * 0.003
    R = np.swapaxes(Rw_m, 1, 2)
    t = -np.einsum("fab,fb->fa", R, c_m)
    Rg, cg = _truth(tg)
    sig = np.tile([0.02, 0.02, 0.04], (len(tg), 1))
    clean = cg + np.einsum("fab,b->fa", Rg, ANTENNA) + rng.normal(size=cg.shape) * sig
    inside = np.flatnonzero((tg > tf[0] + 0.5) & (tg < tf[-1] - 0.5))
    out = np.sort(rng.choice(inside, int(round(outlier_share * len(tg))), replace=False))
    fix = clean.copy()
    d = rng.normal(size=(len(out), 3))
    fix[out] += d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(1, 5, (len(out), 1))
    att = att_clean = sa = None
    if ins:
        sa = np.full(len(tg), np.radians(0.05))
        att_clean = so3_exp(rng.normal(size=(len(tg), 3)) * sa[:, None]) @ Rg
        att = att_clean.copy()
        d = rng.normal(size=(len(out), 3))
        att[out] = so3_exp(d / np.linalg.norm(d, axis=1, keepdims=True)
                           * np.radians(rng.uniform(2, 10, (len(out), 1)))) @ att[out]
    return dict(tf=tf, R=R, t=t, out=out, centre=c_m.mean(axis=0),
                enu_R=map_R.T, enu_t=-map_R.T @ map_t,
                track=GnssTrack(tg, fix, sig, FRAME, "EPSG:4979", att, sa),
                clean=GnssTrack(tg, clean, sig, FRAME, "EPSG:4979", att_clean, sa))


def _at_frame_sets(R, t, tf, track):
    """The alignment as it was: the fixes (and attitudes) interpolated at every frame set
    (dropouts beyond 2.5 fix spacings left out), aligned to the frame sets' antennas."""
    gap = 2.5 * float(np.median(np.diff(track.timestamps)))
    enu, sigma, ok = track.at(tf, gap)
    ant = antenna_positions(R[ok], t[ok], ANTENNA)
    att, sa, att_ok = track.attitude_at(tf[ok], gap)
    if track.enu_from_rig_R is not None and att_ok.all():
        return align_to_gnss_ins(ant, enu[ok], sigma[ok], np.swapaxes(R[ok], 1, 2), att, sa)
    return align_to_gnss(ant, enu[ok], sigma[ok])


def _trials(seed: int, n: int, outlier_share: float, ins: bool) -> dict:
    rng = np.random.default_rng(seed)
    keys = ("rot", "pos", "sigma", "moved_rot", "moved_pos")
    res = {m: {k: [] for k in keys} for m in ("frames", "epochs")}
    exact, pos_pred = [], []
    for _ in range(n):
        k = _case(rng, outlier_share, ins)
        fits = {}
        for track in ("track", "clean"):
            fits["frames", track] = _at_frame_sets(k["R"], k["t"], k["tf"], k[track])
            pe = epoch_poses(k["R"], k["t"], k["tf"], k[track], 0.0)
            fits["epochs", track] = align_poses(pe, ANTENNA)
            if track == "track":
                al = fits["epochs", track]
                idx = np.searchsorted(k["track"].timestamps, pe.times)    # each epoch's fix
                assert np.allclose(k["track"].timestamps[idx], pe.times, rtol=0, atol=1e-9)
                assert len(np.unique(idx)) == len(idx)                    # each fix once
                ok = np.array_equal(idx[~al.inlier], k["out"])
                if ins:
                    ok &= np.array_equal(idx[~al.attitude_inlier], k["out"])
                exact.append(ok)
                pos_pred.append(np.sqrt(np.sum(pe.epochs.sigma[al.inlier] ** 2, axis=1).mean()
                                        / al.inlier.sum()))
        p = k["centre"]
        for m in ("frames", "epochs"):
            e, c = fits[m, "track"].enu_from_map, fits[m, "clean"].enu_from_map
            res[m]["rot"].append(np.degrees(so3_log(e.R @ k["enu_R"].T)))
            res[m]["pos"].append(e.R @ p + e.t - (k["enu_R"] @ p + k["enu_t"]))
            res[m]["sigma"].append(fits[m, "track"].rotation_sigma_deg)
            res[m]["moved_rot"].append(np.degrees(np.linalg.norm(so3_log(e.R @ c.R.T))))
            res[m]["moved_pos"].append(np.linalg.norm(e.R @ p + e.t - (c.R @ p + c.t)))
    out = {"exact": np.array(exact), "pos_pred": float(np.median(pos_pred))}
    for m, r in res.items():
        rot = np.array(r["rot"])
        out[m] = dict(
            rot_rms=float(np.sqrt(np.mean(np.sum(rot ** 2, axis=1)))),
            # the spread of the worst axis against the stated worst-axis sigma
            spread_ratio=float(np.sqrt(np.linalg.eigvalsh(np.cov(rot.T))[-1])
                               / np.median(r["sigma"])),
            pos_rms=float(np.sqrt(np.mean(np.sum(np.array(r["pos"]) ** 2, axis=1)))),
            moved_rot_rms=float(np.sqrt(np.mean(np.square(r["moved_rot"])))),
            moved_pos_rms=float(np.sqrt(np.mean(np.square(r["moved_pos"])))))
    return out


@pytest.mark.parametrize("ins, n", [(False, 300), (True, 150)])
def test_alignment_from_epochs_recovers_enu_from_map_and_rejects_outliers_at_their_epoch(ins, n):
    """14 Hz frame sets, 10 Hz fixes, 5 % outlier epochs of 1-5 m (with INS also 2-10 deg),
    `n` draws against the known enu_from_map. From the epochs: exactly the outlier epochs
    rejected in every draw (positions and attitudes); the rotation's worst-axis spread is the
    stated rotation sigma (0.85-1.2x; measured 1.00-1.05x over seeds 5-12; at the frame sets
    1.15-1.25x optimistic, asserted > 1.1x); the rotation error at most 1.03x that of the
    frame-interpolated alignment on the same data (measured 0.975-1.004x; without outliers
    the old one is ~1 % better in this case: it also takes a part of the fix just outside
    each end of the frame sets, which no pose reaches); the map centre's error is the fixes'
    (0.8-1.25x sqrt(sum sigma^2 / E); measured 0.92-1.04x); the outliers move the result
    less than they moved the old one (nothing leaks into the neighbours: measured 0.72-0.77x
    in rotation, 0.70-0.76x in position; asserted < 0.9x)."""
    r = _trials(seed=5 + ins, n=n, outlier_share=0.05, ins=ins)
    new, old = r["epochs"], r["frames"]
    assert r["exact"].all(), int((~r["exact"]).sum())
    assert 0.85 < new["spread_ratio"] < 1.2, new
    assert old["spread_ratio"] > 1.1, old
    assert new["rot_rms"] <= 1.03 * old["rot_rms"], (new, old)
    assert 0.8 < new["pos_rms"] / r["pos_pred"] < 1.25, (new, r["pos_pred"])
    assert new["pos_rms"] <= 1.03 * old["pos_rms"], (new, old)
    assert new["moved_rot_rms"] < 0.9 * old["moved_rot_rms"], (new, old)
    assert new["moved_pos_rms"] < 0.9 * old["moved_pos_rms"], (new, old)


def test_segment_alignment_counts_epochs_and_leaves_out_the_ones_over_a_gap():
    """A segment with 10 unregistered frame sets inside (over 2.5 median spacings): the epochs
    in that gap are left out, every other epoch within the segment enters once
    (``fixes_used`` counts epochs), a segment with fewer than 3 epochs is not aligned, and no
    registered frame set gives no epoch."""
    rng = np.random.default_rng(2)
    k = _case(rng, 0.0, ins=False)
    frames = np.r_[0:100, 110:len(k["tf"])]
    seg = SegmentPoses(1, frames, k["R"][frames], k["t"][frames])
    g = align_segment(seg, k["tf"], k["track"], ANTENNA, 0.0)
    tg, tf = k["track"].timestamps, k["tf"]
    inside = (tg >= tf[0]) & (tg <= tf[-1])
    in_gap = (tg > tf[99]) & (tg < tf[110])
    assert g.fixes_used == int((inside & ~in_gap).sum()) and in_gap.sum() >= 6
    assert g.to_dict()["fixes_used"] == g.fixes_used and g.alignment.inlier.all()
    e = g.alignment.enu_from_map
    assert np.degrees(np.linalg.norm(so3_log(e.R @ k["enu_R"].T))) < 0.2
    short = SegmentPoses(2, np.arange(3), k["R"][:3], k["t"][:3])
    g = align_segment(short, k["tf"], k["track"], ANTENNA, 0.0)
    assert g.alignment is None and g.fixes_used < 3 and "GNSS epochs" in g.reason
    assert len(epoch_poses(np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0), k["track"],
                           0.0)) == 0
