"""Fuzzing the file readers (issue 7): no input may crash them with anything but an `MvbaError`.

Readers under test: `Rig.load` (rig.yaml), `load_config` (stage configs), `load_tracks`
(tracks.npz) and `SparseModel.load` (model.npz + rig.yaml). Each fuzz test starts from a *valid*
file written by the library itself and corrupts it:

- YAML trees: delete keys, change types, near-miss values (NaN, inf, huge ints, strings for
  numbers, wrong list lengths), nested garbage, unknown keys;
- YAML bytes: truncation, flipped / overwritten / inserted bytes, non-UTF-8 encodings, random bytes,
  hostile YAML (python tags, bad dates, deep nesting, aliases);
- npz files: truncated / flipped bytes, missing keys, wrong dtypes and shapes, wrong version,
  object arrays (pickles), NaN / inf values, out-of-range indices, a .npy or pickle in its place.

The oracle: the reader either returns an object that satisfies the format's invariants (so a
stage can use it without an IndexError later), or raises an `MvbaError` whose message is one line,
not too long, and names the file. Any other exception is a reader bug.

The second half pins the exact message of each hand-picked bad input (readers and the CLI);
`docs/bad_inputs.md` lists them, and `test_bad_input_message` / `test_cli_bad_input` fail when
the table and the code disagree. To print the table rows after changing a message:
`python tests/test_fuzz_readers.py`.

Hypothesis runs derandomised (same examples on every run, no example database); each fuzz test
takes 1-3.5 s.
"""
from __future__ import annotations

import copy
import dataclasses
import importlib
import io
import json
import math
import os
import pickle
import re
import tempfile
import zipfile
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Callable, Literal, Optional

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from _cli import run_cli
from mvba.cameras import camera_from_colmap
from mvba.config import load_config, override, to_dict
from mvba.errors import MvbaError
from mvba.geometry import Rigid3
from mvba.model import SparseModel
from mvba.rig import Rig, RigCamera
from mvba.tracking import Tracks, check_tracks_match_rig, load_tracks, rig_fingerprint

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "bad_inputs.md"

# fixed seed (derandomize), a fixed number of inputs per test and a time budget per input: a
# reader that takes 20 s over one input (a hang, a bomb) fails the test instead of stalling CI
FUZZ = settings(max_examples=150, deadline=timedelta(seconds=20), derandomize=True,
                database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.filter_too_much])

FISHEYE = [190.97, 190.42, 375.5, 239.5, 0.0034, 0.00123, -0.00114, 0.00023]


# =============================================================================== valid inputs

def make_rig() -> Rig:
    """Two fisheye cameras in a stereo pair (the brief's camera, 20 cm vertical baseline)."""
    cams = []
    for i in range(2):
        cam = camera_from_colmap("OPENCV_FISHEYE", 752, 480, FISHEYE, max_ray_angle=1.65)
        q = np.array([math.cos(0.05 * i), 0.0, math.sin(0.05 * i), 0.0])
        cams.append(RigCamera(f"cam{i}", cam, Rigid3(q, [0.0, 0.2 * i, 0.01]), 0.5))
    return Rig(cams, [(0, 1)])


def make_tracks() -> Tracks:
    rng = np.random.default_rng(7)
    F, C, n = 4, 2, 24
    frame = np.sort(rng.integers(0, F, n))
    camera = rng.integers(0, C, n)
    ray = rng.normal(size=(n, 3))
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    ids = rng.integers(0, 10, n) + 10 * np.arange(n)    # no (frame, camera, track) twice
    return Tracks(frame, camera, ids, rng.uniform(0, 480, (n, 2)), ray,
                  rng.uniform(0, 1, n), ["cam0", "cam1"], [f"{f:06d}" for f in range(F)],
                  np.arange(F) / 20.0, "0123456789abcdef", None,
                  {"image_sizes": [[752, 480], [752, 480]]}).sorted()


def make_model() -> SparseModel:
    rng = np.random.default_rng(3)
    F, P, O = 4, 6, 12
    R = np.repeat(np.eye(3)[None], F, 0)
    t = rng.normal(size=(F, 3))
    t[2] = np.nan
    R[2] = np.nan                                       # frame set 2 not registered
    X = rng.normal(size=(P, 4))
    X[:, 3] = np.abs(X[:, 3])
    X[0, 3] = 0.0                                       # one point at infinity
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    return SparseModel(
        rig=make_rig(), frame_names=[f"{f:06d}" for f in range(F)], timestamps=np.arange(F) / 20,
        rig_from_world_R=R, rig_from_world_t=t, keyframes=np.array([0, 1, 3]),
        point_ids=np.arange(P) * 3, points=X, obs_frame=rng.choice([0, 1, 3], O),
        obs_camera=rng.integers(0, 2, O), obs_point=rng.integers(0, P, O),
        obs_pixel=rng.uniform(0, 480, (O, 2)),
        point_cov=np.repeat(np.eye(3)[None] * 1e-4, P, 0),
        pose_cov=np.repeat(np.eye(6)[None] * 1e-6, F, 0), meta={"keyframes": 3})


RIG_TEXT = yaml.safe_dump(make_rig().to_dict(), sort_keys=False, default_flow_style=None,
                          width=100)
TRACKS_BYTES = make_tracks().to_bytes()
MODEL_BYTES = make_model().to_bytes()


def npz_arrays(blob: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(blob), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


TRACKS_ARRAYS = npz_arrays(TRACKS_BYTES)
MODEL_ARRAYS = npz_arrays(MODEL_BYTES)


# =============================================================================== the oracle

def expect_clean(read: Callable, path: Path, mention: Path | None = None):
    """Run `read(path)`: a result, or an `MvbaError` with a one-line message naming the file.

    Any other exception propagates, so hypothesis reports it (and shrinks the input).
    """
    try:
        return read(path)
    except MvbaError as e:
        msg = str(e)
        assert msg, "empty error message"
        assert "\n" not in msg, f"message is not one line: {msg!r}"
        # the longest legitimate message lists every key of a config section (compare-batch's
        # `ceres` has 30+, ~650 characters with a long path): the bound catches runaway ones
        assert len(msg) < 1000, f"message too long ({len(msg)} chars): {msg[:200]!r}..."
        name = str(mention or path)
        assert name in msg, f"message does not name {name}: {msg!r}"
        return None


def check_rig(rig: Rig) -> None:
    """A loaded rig is usable: unique names, finite intrinsics, cameras that map pixels."""
    assert isinstance(rig, Rig) and len(rig) >= 1
    assert len(set(rig.names)) == len(rig.names) and all(isinstance(n, str) for n in rig.names)
    for c in rig.cameras:
        assert np.all(np.isfinite(c.camera.params))
        assert math.isfinite(c.pixel_sigma) and c.pixel_sigma > 0
        assert np.all(np.isfinite(c.cam_from_rig.matrix()))
        w, h = c.camera.width, c.camera.height
        with np.errstate(all="ignore"):                       # odd lenses may give NaN rays,
            rays = c.camera.unproject(np.array([[0.0, 0.0], [w / 2, h / 2], [w - 1, h - 1]]))
            c.camera.project(rays)                            # but must not raise
    for a, b in rig.stereo_pairs:
        assert 0 <= a < len(rig) and 0 <= b < len(rig) and a != b
    back = Rig.from_dict(yaml.safe_load(yaml.safe_dump(rig.to_dict())))   # round trip
    assert back.names == rig.names
    with np.errstate(over="ignore"):                         # np.round(1e300, 9) overflows
        assert rig_fingerprint(rig) == rig_fingerprint(back)  # what tracks/reconstruct compute


def check_tracks(tr: Tracks) -> None:
    """A loaded tracks file satisfies the invariants the tracking/reconstruct stages rely on."""
    n, F, C = len(tr), tr.num_frames, len(tr.camera_names)
    for name in ("frame", "camera", "track_id", "quality"):
        assert getattr(tr, name).shape == (n,), name
    assert tr.pixel.shape == (n, 2) and tr.ray.shape == (n, 3)
    assert tr.timestamps.shape == (F,)
    assert tr.frame_status.shape == (F, C)
    if n:
        assert 0 <= tr.frame.min() and tr.frame.max() < F
        assert 0 <= tr.camera.min() and tr.camera.max() < C
    assert np.all(np.isfinite(tr.pixel)) and np.all(np.isfinite(tr.ray))
    assert all(isinstance(s, str) for s in tr.camera_names + tr.frame_names)
    assert isinstance(tr.stats, dict) and isinstance(tr.rig_fingerprint, str)


def check_model(m: SparseModel) -> None:
    """A loaded model can be indexed by its own observations and keyframes."""
    F, P, O = m.num_frames, len(m.point_ids), len(m.obs_frame)
    check_rig(m.rig)
    assert m.timestamps.shape == (F,) and m.rig_from_world_R.shape == (F, 3, 3)
    assert m.rig_from_world_t.shape == (F, 3) and m.points.shape == (P, 4)
    assert m.obs_camera.shape == m.obs_point.shape == (O,) and m.obs_pixel.shape == (O, 2)
    if O:
        assert 0 <= m.obs_frame.min() and m.obs_frame.max() < F
        assert 0 <= m.obs_camera.min() and m.obs_camera.max() < len(m.rig)
        assert 0 <= m.obs_point.min() and m.obs_point.max() < P
    if len(m.keyframes):
        assert 0 <= m.keyframes.min() and m.keyframes.max() < F
    assert np.all(np.isfinite(m.points)) and np.all(np.isfinite(m.obs_pixel))
    if m.point_cov is not None:
        assert m.point_cov.shape == (P, 3, 3)
    if m.pose_cov is not None:
        assert m.pose_cov.shape == (F, 6, 6)
    assert isinstance(m.meta, dict)


# =============================================================================== strategies

HUGE = [10 ** 400, -(10 ** 400), 2 ** 63, 2 ** 64 + 1, -(2 ** 31) - 1, 1e308, -1e308, 5e-324]
SPECIAL_FLOATS = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e300]
SPECIAL_TEXT = ["", " ", "nan", ".inf", "1e5", "0x10", "null", "~", "yes", "cam0", "cam1",
                "OPENCV_FISHEYE", "EUCM", "PINHOLE", "\x00", "\u00e9\u00f1", "\U0001f600",
                "a" * 300, "2024-13-45", "[1, 2]", "{a: 1}"]

leaf = st.one_of(
    st.none(), st.booleans(), st.integers(-10, 1000), st.integers(), st.sampled_from(HUGE),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(SPECIAL_FLOATS),
    st.text(max_size=12), st.sampled_from(SPECIAL_TEXT), st.binary(max_size=6))
key = st.one_of(st.text(max_size=10), st.sampled_from(
    ["name", "model", "params", "cameras", "stereo_pairs", "width", "height", "cam_from_rig",
     "rotation_wxyz", "translation", "pixel_sigma", "max_ray_angle_deg"]), st.integers(-2, 5))
garbage = st.recursive(
    leaf, lambda inner: st.lists(inner, max_size=4)
    | st.dictionaries(key, inner, max_size=4), max_leaves=12)


def near_miss(value) -> st.SearchStrategy:
    """Values close to `value` that a person could plausibly have typed instead."""
    if isinstance(value, bool):
        return st.sampled_from([not value, 0, 1, "true", None])
    if isinstance(value, (int, float)):
        near = [-value, str(value), [value]]
        if abs(value) < 1e15:  # (also False for NaN)
            near += [int(value), float(value) * 1e200, value + 0.5]
        return st.one_of(st.sampled_from(SPECIAL_FLOATS + HUGE + near), st.floats(-1e4, 1e4))
    if isinstance(value, str):
        swapped = value[1:2] + value[:1] + value[2:]
        return st.sampled_from([swapped, value.lower(), value + " ", "", value * 2, 0, None,
                                [value]])
    if isinstance(value, list):
        return st.one_of(
            st.just(value[:-1]), st.just(value + value[-1:]), st.just([]),
            st.just([str(v) for v in value]), st.just([value]),
            st.lists(st.sampled_from(SPECIAL_FLOATS + HUGE + [True, None, "x"]),
                     min_size=len(value), max_size=len(value)))
    if isinstance(value, dict):
        return st.one_of(st.just({}), st.just(list(value.values())),
                         st.just({**value, "extra_key": 1}))
    return garbage


def _paths(tree, prefix=()):
    yield prefix
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            yield from _paths(v, prefix + (i,))


def _get(tree, path):
    for p in path:
        tree = tree[p]
    return tree


@st.composite
def mutated_tree(draw, base):
    """`base` (a YAML tree) with 1-3 random edits at random places."""
    tree = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        paths = list(_paths(tree))
        # the root rarely: most damage is local, so most examples get past the first check
        path = draw(st.sampled_from(paths[1:] * 20 + paths[:1] if len(paths) > 1 else paths))
        op = draw(st.sampled_from(["near", "near", "near", "delete", "garbage", "add", "wrap"]))
        if not path:
            tree = draw(garbage) if op in ("garbage", "delete") else [tree]
            if not isinstance(tree, (dict, list)):
                break
            continue
        parent, last = _get(tree, path[:-1]), path[-1]
        old = parent[last]
        if op == "delete":
            del parent[last]
        elif op == "near":
            parent[last] = draw(near_miss(old))
        elif op == "garbage":
            parent[last] = draw(garbage)
        elif op == "add" and isinstance(old, dict):
            old[draw(key)] = draw(garbage)
        elif op == "add" and isinstance(old, list):
            old.append(draw(garbage))
        else:
            parent[last] = draw(st.sampled_from([[old], {"value": old}]))
        if not isinstance(tree, (dict, list)):
            break
    return tree


def corrupt_bytes(draw, blob: bytes) -> bytes:
    """Byte-level damage: truncation, flips, overwritten runs, insertions, appended junk."""
    op = draw(st.sampled_from(["flip", "truncate", "overwrite", "insert", "append", "empty",
                               "random"]))
    n = len(blob)
    if op == "truncate":
        return blob[:draw(st.integers(0, max(n - 1, 0)))]
    if op == "empty":
        return b""
    if op == "random":
        return draw(st.binary(max_size=300))
    b = bytearray(blob)
    if op == "flip":
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, n - 1))
            b[i] ^= 1 << draw(st.integers(0, 7))
        return bytes(b)
    i = draw(st.integers(0, n))
    junk = draw(st.binary(min_size=1, max_size=40))
    if op == "overwrite":
        b[i:i + len(junk)] = junk
    elif op == "insert":
        b[i:i] = junk
    else:
        b += junk
    return bytes(b)


@st.composite
def damaged_bytes(draw, blob: bytes):
    return corrupt_bytes(draw, blob)


def dump_yaml(draw, tree) -> bytes:
    """Serialise a tree the way a person or another tool might: block/flow, UTF-8 or not."""
    text = yaml.safe_dump(tree, sort_keys=draw(st.booleans()),
                          default_flow_style=draw(st.sampled_from([None, True, False])),
                          allow_unicode=draw(st.booleans()))
    enc = draw(st.sampled_from(["utf-8"] * 12 + ["utf-8-sig", "utf-16", "latin-1"]))
    return text.encode(enc, errors="replace")


HOSTILE_YAML = [  # (id, what, text): given to Rig.load and load_config, messages pinned below
    ("python-tag", "`!!python/object/apply:os.system` at the top",
     "!!python/object/apply:os.system ['echo pwned']\n"),
    ("python-tuple", "`!!python/tuple` value", "cameras: !!python/tuple [1, 2]\n"),
    ("bad-date", "unquoted `2024-13-45` (a YAML date with month 13)",
     "cameras:\n  - name: 2024-13-45\n"),
    ("nesting", "400 nested flow lists", "cameras: " + "[" * 400 + "]" * 400 + "\n"),
    ("deep-nesting", "1200 nested flow lists", "cameras: " + "[" * 1200 + "]" * 1200 + "\n"),
    ("recursive-alias", "`&a [*a]` (alias inside itself)", "a: &a [*a]\n"),
    ("alias", "anchors and aliases", "a: &x [1, 2]\nb: *x\ncameras: *x\n"),
    ("undefined-alias", "`*undefined`", "cameras: *undefined\n"),
    ("duplicate-key", "`cameras:` twice", "cameras: []\ncameras: []\n"),
    ("tab-indent", "a tab before the first key", "\tcameras: []\n"),
    ("unclosed-list", "`cameras: [1, 2` (no `]`)", "cameras: [1, 2\n"),
    ("two-documents", "two YAML documents", "--- {}\n--- {}\n"),
    ("bad-binary", "`!!binary` that is not base64", "cameras: !!binary 'not base64!'\n"),
    ("bad-timestamp", "`!!timestamp 'yesterday'`", "cameras: !!timestamp 'yesterday'\n"),
    ("bad-int-tag", "`!!int 'x'`", "cameras: !!int 'x'\n"),
    ("bad-float-tag", "`!!float '1.0.0'`", "cameras: !!float '1.0.0'\n"),
    ("set", "`!!set {a, b}`", "cameras: !!set {a, b}\n"),
    ("5000-digit-int", "an integer with 5001 digits", "cameras: 1" + "0" * 5000 + "\n"),
    ("yaml-version", "`%YAML 9.9` directive", "%YAML 9.9\n--- {}\n"),
    ("control-chars", "BEL, NUL and ESC bytes", "\x07\x00\x1b"),
    ("double-bom", "two byte-order marks", "\ufeff\ufeffcameras: []\n"),
    ("list-key", "a list as a mapping key", "? [a, b]\n: 1\n"),
    ("mapping-key", "a mapping as a mapping key", "? {a: 1}\n: 1\n"),
    # issue 14: bounded work (each answered in well under a second, test_hostile_yaml_is_fast)
    ("alias-bomb", "a \"billion laughs\": 9 levels of 10 aliases (10^10 values expanded)",
     "a0: &a0 [x, x, x, x, x, x, x, x, x, x]\n"
     + "".join(f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]\n" for i in range(1, 10))
     + "cameras: *a9\n"),
    ("alias-bomb-in-value", "the same bomb as a camera's `params`",
     "b0: &b0 [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]\n"
     + "".join(f"b{i}: &b{i} [{', '.join([f'*b{i - 1}'] * 10)}]\n" for i in range(1, 10))
     + "cameras: [{name: cam0, model: PINHOLE, width: 10, height: 10, params: *b9}]\n"),
    ("too-large", "an 11 MB file (a long comment)",
     "cameras: []\n#" + "x" * 11_000_000 + "\n"),
]


@pytest.mark.parametrize("key", ["alias-bomb", "alias-bomb-in-value", "too-large"])
def test_hostile_yaml_is_fast(tmp_path, key):
    """The alias bombs and the oversized file are refused in bounded time by both readers
    (before issue 14: hours for the bomb, 43 s for a 60 MB rig.yaml)."""
    import time

    from mvba.config import load_config
    from mvba.errors import MvbaError
    from mvba.rig import Rig

    text = dict((k, t) for k, _, t in HOSTILE_YAML)[key]
    p = tmp_path / "x.yaml"
    p.write_text(text, encoding="utf-8")
    for read in (Rig.load, lambda q: load_config(FuzzConfig, q)):
        t0 = time.perf_counter()
        with pytest.raises(MvbaError):
            read(p)
        assert time.perf_counter() - t0 < 2.0


# =============================================================================== Rig.load

def _write(tmp: Path, name: str, data: bytes) -> Path:
    p = tmp / name
    p.write_bytes(data)
    return p


def _read_rig(path):
    rig = Rig.load(path)
    check_rig(rig)
    return rig


RIG_TREE = make_rig().to_dict()


def test_valid_files_load(tmp_path):
    """The starting points are valid: the readers accept what the library writes, unchanged,
    including an empty tracks file and the streaming tracks writer's output."""
    rig = _read_rig(_write(tmp_path, "rig.yaml", RIG_TEXT.encode()))
    assert rig.names == ["cam0", "cam1"] and rig.stereo_pairs == [(0, 1)]
    tr = _read_tracks(_write(tmp_path, "tracks.npz", TRACKS_BYTES))
    ref = make_tracks()
    np.testing.assert_array_equal(tr.ray, ref.ray)
    assert tr.stats == ref.stats and tr.frame_names == ref.frame_names
    assert check_tracks_match_rig(tr, make_rig()) is False     # another fingerprint
    empty = ref.select(np.zeros(len(ref), bool))
    assert len(_read_tracks(empty.save(tmp_path / "empty" / "tracks.npz"))) == 0
    from mvba.tracking.store import ROW_COLUMNS, write_tracks_streaming
    half = len(ref) // 2
    chunks = [{k: getattr(ref, k)[sl] for k in ROW_COLUMNS}
              for sl in (slice(0, half), slice(half, None))]
    streamed = write_tracks_streaming(tmp_path / "streamed.npz", chunks, ref.camera_names,
                                      ref.frame_names, ref.timestamps, ref.rig_fingerprint,
                                      ref.frame_status, ref.stats)
    np.testing.assert_array_equal(_read_tracks(streamed).pixel, ref.pixel)
    folder = make_model().save(tmp_path / "model")
    m = _read_model(folder)
    np.testing.assert_array_equal(m.points, make_model().points)
    assert m.pose_cov.shape == (4, 6, 6) and m.meta == {"keyframes": 3}


@FUZZ
@given(st.data())
def test_fuzz_rig_yaml_trees(data):
    tree = data.draw(mutated_tree(RIG_TREE))
    with tempfile.TemporaryDirectory() as tmp:
        path = _write(Path(tmp), "rig.yaml", dump_yaml(data.draw, tree))
        expect_clean(_read_rig, path)


@FUZZ
@given(st.data())
def test_fuzz_rig_yaml_bytes(data):
    blob = data.draw(damaged_bytes(RIG_TEXT.encode()))
    if data.draw(st.integers(0, 5)) == 5:
        blob = blob.decode("utf-8", errors="ignore").encode(
            data.draw(st.sampled_from(["latin-1", "utf-16", "cp1252"])), errors="replace")
    with tempfile.TemporaryDirectory() as tmp:
        expect_clean(_read_rig, _write(Path(tmp), "rig.yaml", blob))


# =============================================================================== load_config

@dataclass
class Lens:
    model: Literal["OPENCV_FISHEYE", "EUCM"] = "EUCM"      # camera model
    params: tuple[float, float] = (0.6, 1.1)               # alpha, beta
    limit_deg: Optional[float] = None                      # FOV cap (None: the model's)


@dataclass
class FuzzConfig:
    name: str = "rig"                                      # a label
    size: tuple[int, int] = (752, 480)                     # width, height
    sigmas: list[float] = field(default_factory=lambda: [0.5, 0.7])   # one per camera
    lens: Lens = field(default_factory=Lens)               # nested section
    maybe_lens: Optional[Lens] = None                      # optional nested section
    mode: Literal["fast", "exact"] = "fast"                # one of two
    enabled: bool = True                                   # a switch
    seed: int = 0                                          # an integer
    out: Optional[Path] = None                             # a path
    extra: dict = field(default_factory=dict)              # free-form mapping
    tags: list = field(default_factory=list)               # free-form list
    anything: int | str | None = None                      # a union

    def validate(self) -> None:
        from mvba.errors import ConfigError
        if self.seed < 0:
            raise ConfigError(f"'seed' must be >= 0, found {self.seed}")


def _stage_configs() -> list[tuple[str, str]]:
    """(module, class) of every stage config that exists in this tree when the tests run."""
    found = [("tests.test_fuzz_readers", "FuzzConfig")]
    for mod in sorted((REPO / "mvba").rglob("*.py")):
        text = mod.read_text(encoding="utf-8", errors="replace")
        name = ".".join(mod.relative_to(REPO).with_suffix("").parts)
        for m in re.finditer(r"^@dataclass[^\n]*\nclass (\w+Config)\b", text, re.M):
            found.append((name, m.group(1)))
    return found


def _config_class(module: str, cls: str):
    if module == "tests.test_fuzz_readers":
        return FuzzConfig
    try:
        c = getattr(importlib.import_module(module), cls)
    except Exception as e:  # a stage being written right now may not import: not our bug
        pytest.skip(f"{module}.{cls} does not import ({type(e).__name__}: {e})")
    if not dataclasses.is_dataclass(c):
        pytest.skip(f"{module}.{cls} is not a dataclass")
    try:
        c()
    except TypeError:
        pytest.skip(f"{module}.{cls} has required fields (not loaded from YAML alone)")
    return c


CONFIGS = _stage_configs()


@pytest.mark.parametrize("module, cls", CONFIGS, ids=[c for _, c in CONFIGS])
def test_fuzz_load_config(module, cls):
    cfg_cls = _config_class(module, cls)
    base = to_dict(cfg_cls())

    def read(path):
        cfg = load_config(cfg_cls, path)
        assert isinstance(cfg, cfg_cls)
        return cfg

    @settings(FUZZ, max_examples=120)
    @given(st.data())
    def run(data):
        choice = data.draw(st.sampled_from(["tree", "tree", "bytes", "garbage"]))
        if choice == "tree":
            blob = dump_yaml(data.draw, data.draw(mutated_tree(base)))
        elif choice == "bytes":
            blob = data.draw(damaged_bytes(yaml.safe_dump(base).encode()))
        else:
            blob = dump_yaml(data.draw, data.draw(garbage))
        with tempfile.TemporaryDirectory() as tmp:
            expect_clean(read, _write(Path(tmp), "config.yaml", blob))

    run()


@FUZZ
@given(st.dictionaries(st.sampled_from(["seed", "name", "size", "lens.model", "lens.params",
                                        "lens.nope", "nope", "lens", "mode", "extra.x"]),
                       garbage, max_size=3))
def test_fuzz_override(values):
    """CLI option values reach `override`: anything wrong is a ConfigError naming the source."""
    try:
        override(FuzzConfig(), values, source="command line")
    except MvbaError as e:
        assert "command line" in str(e) and "\n" not in str(e)


# =============================================================================== load_tracks

def _savez(arrays: dict, compressed: bool) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return buf.getvalue()


def arrays_like(ref: np.ndarray) -> st.SearchStrategy:
    """Arrays that are wrong in dtype, shape or value compared with `ref`."""
    n = ref.shape[0] if ref.ndim else 1
    dtypes = st.sampled_from([np.int8, np.int16, np.int32, np.int64, np.uint64, np.float16,
                              np.float32, np.float64, np.complex128, np.bool_, "U3", "S3",
                              "datetime64[s]"])
    shapes = st.sampled_from([(), (0,), (n,), (n + 1,), (n, 1), (n, 2), (n, 3), (1, n),
                              (2, 2, 2), ref.shape])

    def wild(shape_dtype):
        shape, dtype = shape_dtype
        return hnp.arrays(dtype, shape)

    same_dtype_bad_values = st.just(ref).flatmap(
        lambda r: hnp.arrays(r.dtype, r.shape) if r.dtype.kind in "iufc" and r.size
        else st.just(r[:0] if r.ndim else r))
    special = st.sampled_from([np.nan, np.inf, -np.inf, -1, 2 ** 31, 1e30]).map(
        lambda v: _with_value(ref, v))
    objects = st.sampled_from([np.array([{"a": 1}, None], dtype=object),
                               np.array(None, dtype=object), np.array([[1], [2, 3]], dtype=object)])
    return st.one_of(special, same_dtype_bad_values, st.tuples(shapes, dtypes).flatmap(wild),
                     st.tuples(shapes, dtypes).flatmap(wild), objects)


def _with_value(ref: np.ndarray, v) -> np.ndarray:
    a = np.array(ref, dtype=np.result_type(ref.dtype, np.float64)
                 if ref.dtype.kind in "iufb" else ref.dtype, copy=True)
    if a.size and a.dtype.kind in "iufc":
        a.reshape(-1)[a.size // 2] = v
    return a


@st.composite
def damaged_npz(draw, arrays: dict, extra_keys=("version",)):
    """An npz from `arrays` with keys dropped or replaced; returns (bytes, needs_pickle)."""
    arrays = dict(arrays)
    needs_pickle = False
    for _ in range(draw(st.integers(1, 3))):
        k = draw(st.sampled_from(sorted(arrays) + ["bogus"]))
        op = draw(st.sampled_from(["replace"] * 6 + ["drop"] * 2 + ["version", "format"]))
        if op == "drop":
            arrays.pop(k, None)
        elif op == "version":
            arrays["version"] = draw(st.sampled_from(
                [np.array(2), np.array(0), np.array(-1), np.array("1"), np.array([1, 1]),
                 np.array(1.5), np.array(1e30), np.array([]), np.array(True), np.array(b"1")]))
        elif op == "format":
            arrays["format"] = draw(st.sampled_from(
                [np.array("mvba-model"), np.array("mvba-tracks"), np.array(["mvba-tracks"]),
                 np.array(1), np.array(b"mvba-tracks")]))
        else:
            ref = arrays.get(k, np.zeros(3))
            arrays[k] = draw(arrays_like(ref))
            needs_pickle |= arrays[k].dtype == object
    blob = _savez(arrays, draw(st.booleans()))
    if draw(st.integers(0, 7)) == 7:
        blob = corrupt_bytes(draw, blob)
    return blob


def _read_tracks(path):
    tr = load_tracks(path)
    check_tracks(tr)
    return tr


@FUZZ
@given(st.data())
def test_fuzz_tracks_bytes(data):
    blob = data.draw(damaged_bytes(TRACKS_BYTES))
    with tempfile.TemporaryDirectory() as tmp:
        expect_clean(_read_tracks, _write(Path(tmp), "tracks.npz", blob))


@settings(FUZZ, max_examples=250)
@given(damaged_npz(TRACKS_ARRAYS))
def test_fuzz_tracks_arrays(blob):
    with tempfile.TemporaryDirectory() as tmp:
        expect_clean(_read_tracks, _write(Path(tmp), "tracks.npz", blob))


# ---------------------------------------------------------- issue 14: markers, TUM, PNG depth
def _marker_folder(tmp: Path, marker: bytes) -> Path:
    """A workspace-like folder: two output files and the marker bytes given."""
    ws = tmp / "ws"
    ws.mkdir()
    (ws / "model.npz").write_bytes(b"m" * 10)
    (ws / "report.json").write_text("{}")
    (ws / ".mvba-output.json").write_bytes(marker)
    return ws


def _valid_marker() -> bytes:
    from mvba.io.manifest import fingerprint, marker_text

    with tempfile.TemporaryDirectory() as tmp:
        ws = Path(tmp)
        (ws / "model.npz").write_bytes(b"m" * 10)
        (ws / "report.json").write_text("{}")
        fp = fingerprint({"tracks": ws / "model.npz"}, {"a": 1})
        return marker_text("workspace", ws, fp, ["model.npz", "report.json"]).encode()


MARKER_BYTES = _valid_marker()


def _read_marker_like_a_stage(ws: Path):
    """What a stage does with an existing output: ownership, then reuse."""
    from mvba.io.manifest import fingerprint, folder_kind, replaceable, reuse_problem

    kind = folder_kind(ws)
    ok = replaceable(ws, "workspace")
    why = reuse_problem(ws, "workspace", fingerprint({"tracks": ws / "model.npz"}, {"a": 1}))
    assert kind in (None, "workspace", "sequence", "colmap") or isinstance(kind, str)
    assert isinstance(ok, bool) and (why is None or isinstance(why, str))
    return why


@FUZZ
@given(st.data())
def test_fuzz_output_marker(data):
    """Damaged, truncated or hostile .mvba-output.json: the ownership and reuse checks answer
    (never raise); the valid marker is reused."""
    blob = data.draw(damaged_bytes(MARKER_BYTES))
    with tempfile.TemporaryDirectory() as tmp:
        ws = _marker_folder(Path(tmp), blob)
        why = expect_clean(_read_marker_like_a_stage, ws)
        if blob == MARKER_BYTES:
            assert why is None


@FUZZ
@given(st.data())
def test_fuzz_marker_json_trees(data):
    """Markers that are valid JSON of the wrong shape (types swapped, outputs naming other
    paths): answered, never raised, never reused unless intact."""
    tree = json.loads(MARKER_BYTES)
    tree = data.draw(mutated_tree(tree))
    with tempfile.TemporaryDirectory() as tmp:
        ws = _marker_folder(Path(tmp), json.dumps(tree, default=str).encode())
        expect_clean(_read_marker_like_a_stage, ws)


def _gt_text() -> bytes:
    lines = [f"{0.05 * i:.6f} {i * 0.1:.3f} 0 1.5 0 0 0 1" for i in range(40)]
    return ("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(lines) + "\n").encode()


GT_BYTES = _gt_text()


def _read_and_match_gt(path: Path):
    from mvba.io.tum import match_groundtruth, read_tum

    gt = read_tum(path)
    idx, cov = match_groundtruth(gt, np.arange(40) * 0.05, str(path))
    assert idx.shape == (40,) and cov["matched"] == int((idx >= 0).sum()) >= 3
    return idx


@FUZZ
@given(st.data())
def test_fuzz_groundtruth(data):
    """A damaged groundtruth.txt: read and matched by timestamp, or one InputError."""
    blob = data.draw(damaged_bytes(GT_BYTES))
    with tempfile.TemporaryDirectory() as tmp:
        expect_clean(_read_and_match_gt, _write(Path(tmp), "groundtruth.txt", blob))


def _png16() -> bytes:
    import struct
    import zlib

    import cv2

    img = (np.arange(64 * 48, dtype=np.uint16).reshape(48, 64) * 13) % 4096
    ok, png = cv2.imencode(".png", img)
    png = png.tobytes()
    body = b"sBIT" + bytes([12])
    chunk = struct.pack(">I", 1) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    return png[:33] + chunk + png[33:]


PNG16_BYTES = _png16()


def _read_png(path: Path):
    """`mvba.io.images`' way to read a frame: decoded, bit depth from sBIT, 8-bit grey."""
    import cv2

    from mvba.io.images import png_significant_bits, to_gray8

    bits = png_significant_bits(path)
    assert bits is None or 1 <= bits <= 16
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is not None and img.size:
        g = to_gray8(img, bits if img.dtype == np.uint16 else None)
        assert g.dtype == np.uint8 and g.ndim == 2
    return bits


@FUZZ
@given(st.data())
def test_fuzz_png_bit_depth(data):
    """Damaged 16-bit PNGs with an sBIT chunk: the bit depth is read or None, never raised."""
    blob = data.draw(damaged_bytes(PNG16_BYTES))
    with tempfile.TemporaryDirectory() as tmp:
        expect_clean(_read_png, _write(Path(tmp), "000000.png", blob))


def _not_an_npz() -> dict[str, tuple[str, bytes]]:
    """Other kinds of file under the name of an npz: {id: (what, bytes)}."""
    npy = io.BytesIO()
    np.save(npy, np.arange(5))
    obj = io.BytesIO()
    np.save(obj, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    zip_other = io.BytesIO()
    with zipfile.ZipFile(zip_other, "w") as zf:
        zf.writestr("readme.txt", "hello")
        zf.writestr("frame.npy", b"\x93NUMPY garbage")
    empty_zip = io.BytesIO()
    zipfile.ZipFile(empty_zip, "w").close()
    objects = {k: np.array(list(v.reshape(-1)) or [None], dtype=object)
               for k, v in TRACKS_ARRAYS.items()}
    return {
        "npy": ("a single `.npy` array", npy.getvalue()),
        "object-npy": ("a `.npy` object array (pickle)", obj.getvalue()),
        "pickle": ("a Python pickle", pickle.dumps({"frame": [1, 2]})),
        "text": ("a CSV text file", b"frame,camera\n1,2\n"),
        "other-zip": ("a zip of other files, one a broken `.npy`", zip_other.getvalue()),
        "empty-zip": ("an empty zip archive", empty_zip.getvalue()),
        "object-arrays": ("every array saved as an object array", _savez(objects, False)),
    }


NOT_AN_NPZ = _not_an_npz()


# =============================================================================== SparseModel.load

def _read_model(folder):
    m = SparseModel.load(folder)
    check_model(m)
    return m


@FUZZ
@given(st.data())
def test_fuzz_model_bytes(data):
    blob = data.draw(damaged_bytes(MODEL_BYTES))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "rig.yaml").write_text(RIG_TEXT)
        _write(tmp, "model.npz", blob)
        expect_clean(_read_model, tmp)


@settings(FUZZ, max_examples=250)
@given(damaged_npz(MODEL_ARRAYS))
def test_fuzz_model_arrays(blob):
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "rig.yaml").write_text(RIG_TEXT)
        _write(tmp, "model.npz", blob)
        expect_clean(_read_model, tmp)


@settings(FUZZ, max_examples=60)
@given(st.data())
def test_fuzz_model_rig(data):
    """A valid model.npz next to a damaged (or missing) rig.yaml, or one for another rig."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _write(tmp, "model.npz", MODEL_BYTES)
        choice = data.draw(st.sampled_from(["tree", "bytes", "missing"]))
        if choice == "tree":
            _write(tmp, "rig.yaml", dump_yaml(data.draw, data.draw(mutated_tree(RIG_TREE))))
        elif choice == "bytes":
            _write(tmp, "rig.yaml", data.draw(damaged_bytes(RIG_TEXT.encode())))
        expect_clean(_read_model, tmp)


def test_model_for_a_rig_with_fewer_cameras(tmp_path):
    """Observations of camera 1 with a one-camera rig.yaml: an InputError, not an IndexError."""
    d = make_rig().to_dict()
    d["cameras"] = d["cameras"][:1]
    d["stereo_pairs"] = []
    (tmp_path / "rig.yaml").write_text(yaml.safe_dump(d))
    _write(tmp_path, "model.npz", MODEL_BYTES)
    assert expect_clean(_read_model, tmp_path) is None


# =============================================================================== pinned messages
# Each case: (id, bad input in words, reader, builder). The builder writes the bad input under
# `tmp` and returns what to hand to the reader. The reader's exact message (with the temporary
# folder written `<tmp>`) is listed in docs/bad_inputs.md under the same id.

def _rig_edit(edit: Callable[[dict], None]) -> Callable[[Path], Path]:
    def build(tmp: Path) -> Path:
        d = copy.deepcopy(RIG_TREE)
        edit(d)
        return _write(tmp, "rig.yaml", yaml.safe_dump(d, sort_keys=False).encode())
    return build


def _file(name: str, content: str | bytes) -> Callable[[Path], Path]:
    blob = content.encode() if isinstance(content, str) else content
    return lambda tmp: _write(tmp, name, blob)


def _rig_text(text: str | bytes) -> Callable[[Path], Path]:
    return _file("rig.yaml", text)


def _cfg_text(text: str | bytes) -> Callable[[Path], Path]:
    return _file("config.yaml", text)


def _tracks_npz(edit: Callable[[dict], None] | None = None, blob: bytes | None = None):
    def build(tmp: Path) -> Path:
        if blob is not None:
            return _write(tmp, "tracks.npz", blob)
        arrays = dict(TRACKS_ARRAYS)
        edit(arrays)
        return _write(tmp, "tracks.npz", _savez(arrays, True))
    return build


def _model_npz(edit: Callable[[dict], None] | None = None, blob: bytes | None = None,
               rig: str | None = RIG_TEXT):
    def build(tmp: Path) -> Path:
        if rig is not None:
            (tmp / "rig.yaml").write_text(rig)
        if blob is None:
            arrays = dict(MODEL_ARRAYS)
            edit(arrays)
            blob_ = _savez(arrays, True)
        else:
            blob_ = blob
        _write(tmp, "model.npz", blob_)
        return tmp
    return build


def _set(key, value):
    def edit(d):
        d[key] = value
    return edit


def _drop(key):
    return lambda d: d.pop(key)


def _cam0(**changes):
    return lambda d: d["cameras"][0].update(changes)


def _pose0(**changes):
    return lambda d: d["cameras"][0]["cam_from_rig"].update(changes)


def _with(key, index, value):
    """Set element `index` of array `key` (integer arrays widened to int64 first)."""
    def edit(d):
        a = np.array(d[key], dtype=np.int64 if d[key].dtype.kind in "iu" else d[key].dtype)
        a.reshape(-1)[index] = value
        d[key] = a
    return edit


def _duplicate_row(d: dict) -> None:
    for k in ("frame", "camera", "track_id"):
        a = np.array(d[k])
        a[1] = a[0]
        d[k] = a


def _zip_bomb(path: Path) -> Path:
    """A tracks.npz whose `ray.npy` member expands to 100 MB of zeros (about 0.1 MB on disk)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for k, v in TRACKS_ARRAYS.items():
            if k == "ray":
                continue
            with z.open(f"{k}.npy", "w") as f:
                np.lib.format.write_array(f, np.asanyarray(v), allow_pickle=False)
        with z.open("ray.npy", "w", force_zip64=True) as f:
            n = 100_000_000 // 12
            np.lib.format.write_array_header_2_0(
                f, {"descr": "<f4", "fortran_order": False, "shape": (n, 3)})
            block = bytes(12 * 100_000)
            for _ in range(n // 100_000):
                f.write(block)
            f.write(bytes(12 * (n % 100_000)))
    return path


def _lying_header(path: Path, arrays: dict) -> Path:
    """An npz whose `frame.npy` header declares 10^12 rows (numpy would allocate them)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for k, v in arrays.items():
            with z.open(f"{k}.npy", "w") as f:
                if k == "frame":
                    np.lib.format.write_array_header_2_0(
                        f, {"descr": "<i4", "fortran_order": False, "shape": (10 ** 12,)})
                    f.write(np.asarray(v, "<i4").tobytes())
                else:
                    np.lib.format.write_array(f, np.asanyarray(v), allow_pickle=False)
    return path


def _flip_in_member(blob: bytes, member: str) -> bytes:
    """`blob` (a zip) with one byte of `member`'s compressed data inverted."""
    info = zipfile.ZipFile(io.BytesIO(blob)).getinfo(member)
    head = info.header_offset
    name_len, extra_len = np.frombuffer(blob[head + 26:head + 30], "<u2")
    i = head + 30 + int(name_len) + int(extra_len) + info.compress_size // 2
    return blob[:i] + bytes([blob[i] ^ 0xFF]) + blob[i + 1:]


def _missing(name):
    return lambda tmp: tmp / name


def _folder_named(name):
    def build(tmp: Path) -> Path:
        (tmp / name).mkdir()
        return tmp / name
    return build


def _empty_dir(tmp: Path) -> Path:
    return _folder_named("empty")(tmp)


def _read_cfg(path):
    return load_config(FuzzConfig, path)


def _tracks_for_rig(path):
    return check_tracks_match_rig(load_tracks(path), make_rig(), source=str(path))


RIG_NAN = RIG_TEXT.replace("190.97", ".nan", 1)
LOAD_RIG, LOAD_CFG, LOAD_TRACKS, LOAD_MODEL = Rig.load, _read_cfg, load_tracks, SparseModel.load

CASES = [
    # ------------------------------------------------------------------ rig.yaml (Rig.load)
    ("rig-missing", "no file at the path", LOAD_RIG, _missing("rig.yaml")),
    ("rig-folder", "the path is a folder", LOAD_RIG, _folder_named("rig.yaml")),
    ("rig-empty-file", "empty file", LOAD_RIG, _rig_text("")),
    ("rig-not-yaml", "unclosed `[`", LOAD_RIG, _rig_text("cameras: [\n")),
    ("rig-truncated", "valid file cut in half", LOAD_RIG,
     _rig_text(RIG_TEXT[:len(RIG_TEXT) // 2])),
    ("rig-not-utf8", "Latin-1 encoded (`cäm0`)", LOAD_RIG,
     _rig_text(RIG_TEXT.replace("cam0", "c\u00e4m0").encode("latin-1"))),
    ("rig-binary", "bytes 0..255", LOAD_RIG, _rig_text(bytes(range(256)))),
    ("rig-top-level-list", "a list instead of a mapping", LOAD_RIG, _rig_text("- cam0\n- cam1\n")),
    ("rig-unknown-key", "top-level `stereo:`", LOAD_RIG, _rig_edit(_set("stereo", []))),
    ("rig-misspelled-camera-key", "`pixel_sigam:`", LOAD_RIG,
     _rig_edit(_cam0(pixel_sigam=0.5))),
    ("rig-no-cameras", "`cameras: []`", LOAD_RIG, _rig_edit(_set("cameras", []))),
    ("rig-camera-not-mapping", "`cameras: [cam0, ...]`", LOAD_RIG,
     _rig_edit(lambda d: d["cameras"].__setitem__(0, "cam0"))),
    ("rig-missing-params", "a camera without `params`", LOAD_RIG,
     _rig_edit(lambda d: d["cameras"][0].pop("params"))),
    ("rig-name-not-string", "`name: 7`", LOAD_RIG, _rig_edit(_cam0(name=7))),
    ("rig-width-string", "`width: '752'`", LOAD_RIG, _rig_edit(_cam0(width="752"))),
    ("rig-width-float", "`width: 752.0`", LOAD_RIG, _rig_edit(_cam0(width=752.0))),
    ("rig-width-huge", "`width: 10**30`", LOAD_RIG, _rig_edit(_cam0(width=10 ** 30))),
    ("rig-params-nan", "NaN distortion coefficients", LOAD_RIG,
     _rig_edit(_cam0(params=FISHEYE[:4] + [math.nan] * 4))),
    ("rig-params-inf", "`fx: .inf`", LOAD_RIG, _rig_edit(_cam0(params=[math.inf] + FISHEYE[1:]))),
    ("rig-params-huge-int", "`fx: 10**400` (beyond the float range)", LOAD_RIG,
     _rig_edit(_cam0(params=[10 ** 400] + FISHEYE[1:]))),
    ("rig-params-strings", "params quoted as strings", LOAD_RIG,
     _rig_edit(_cam0(params=[str(v) for v in FISHEYE]))),
    ("rig-params-short", "5 of the 8 OPENCV_FISHEYE params", LOAD_RIG,
     _rig_edit(_cam0(params=FISHEYE[:5]))),
    ("rig-params-zero-focal", "`fx: 0`", LOAD_RIG, _rig_edit(_cam0(params=[0.0] + FISHEYE[1:]))),
    # issue 14: a camera masked out entirely was reported as "dark"; k1 1e6 was accepted
    ("rig-cx-far-outside", "`cx: 5000` (the image circle beside the image)", LOAD_RIG,
     _rig_edit(_cam0(params=FISHEYE[:2] + [5000.0] + FISHEYE[3:]))),
    ("rig-fx-tiny", "`fx: 1e-300, fy: 1e-300`", LOAD_RIG,
     _rig_edit(_cam0(params=[1e-300, 1e-300] + FISHEYE[2:]))),
    ("rig-max-angle-tiny", "`max_ray_angle_deg: 1e-9`", LOAD_RIG,
     _rig_edit(_cam0(max_ray_angle_deg=1e-9))),
    ("rig-k1-huge", "`k1: 1e6` (every ray on the optical axis)", LOAD_RIG,
     _rig_edit(_cam0(params=FISHEYE[:4] + [1e6] + FISHEYE[5:]))),
    ("rig-name-parent-path", "`name: ../other` (track read another folder)", LOAD_RIG,
     _rig_edit(_cam0(name="../other"))),
    ("rig-name-absolute-path", "`name: /etc`", LOAD_RIG, _rig_edit(_cam0(name="/etc"))),
    ("rig-unknown-model", "`model: KANNALA`", LOAD_RIG, _rig_edit(_cam0(model="KANNALA"))),
    ("rig-max-angle-nan", "`max_ray_angle_deg: .nan`", LOAD_RIG,
     _rig_edit(_cam0(max_ray_angle_deg=math.nan))),
    ("rig-max-angle-range", "`max_ray_angle_deg: 270`", LOAD_RIG,
     _rig_edit(_cam0(max_ray_angle_deg=270))),
    ("rig-translation-nan", "NaN in `cam_from_rig.translation`", LOAD_RIG,
     _rig_edit(_pose0(translation=[0.0, math.nan, 0.0]))),
    ("rig-translation-short", "a 2-vector translation", LOAD_RIG,
     _rig_edit(_pose0(translation=[0.0, 0.0]))),
    ("rig-quaternion-not-unit", "`rotation_wxyz: [1, 1, 0, 0]`", LOAD_RIG,
     _rig_edit(_pose0(rotation_wxyz=[1, 1, 0, 0]))),
    ("rig-quaternion-zero", "`rotation_wxyz: [0, 0, 0, 0]`", LOAD_RIG,
     _rig_edit(_pose0(rotation_wxyz=[0, 0, 0, 0]))),
    ("rig-pose-missing-rotation", "`cam_from_rig` without `rotation_wxyz`", LOAD_RIG,
     _rig_edit(lambda d: d["cameras"][0]["cam_from_rig"].pop("rotation_wxyz"))),
    ("rig-pixel-sigma-zero", "`pixel_sigma: 0`", LOAD_RIG, _rig_edit(_cam0(pixel_sigma=0))),
    ("rig-pixel-sigma-string", "`pixel_sigma: half`", LOAD_RIG,
     _rig_edit(_cam0(pixel_sigma="half"))),
    ("rig-image-blur-zero", "`image_blur_px: 0`", LOAD_RIG, _rig_edit(_cam0(image_blur_px=0))),
    ("rig-image-blur-string", "`image_blur_px: sharp`", LOAD_RIG,
     _rig_edit(_cam0(image_blur_px="sharp"))),
    ("rig-duplicate-names", "two cameras named `cam0`", LOAD_RIG,
     _rig_edit(lambda d: d["cameras"][1].update(name="cam0"))),
    ("rig-pair-unknown-camera", "`stereo_pairs: [[cam0, cam9]]`", LOAD_RIG,
     _rig_edit(_set("stereo_pairs", [["cam0", "cam9"]]))),
    ("rig-pair-self", "`stereo_pairs: [[cam0, cam0]]`", LOAD_RIG,
     _rig_edit(_set("stereo_pairs", [["cam0", "cam0"]]))),
    ("rig-pair-unhashable", "`stereo_pairs: [[[cam0], cam1]]`", LOAD_RIG,
     _rig_edit(_set("stereo_pairs", [[["cam0"], "cam1"]]))),
    ("rig-pairs-not-list", "`stereo_pairs: cam0,cam1`", LOAD_RIG,
     _rig_edit(_set("stereo_pairs", "cam0,cam1"))),
    # ------------------------------------------- stage configs (load_config; FuzzConfig above)
    ("config-missing", "no file at the path", LOAD_CFG, _missing("config.yaml")),
    ("config-unknown-key", "`nmae: x`", LOAD_CFG, _cfg_text("nmae: x\n")),
    ("config-misspelled-nested-key", "`lens: {modle: EUCM}`", LOAD_CFG,
     _cfg_text("lens: {modle: EUCM}\n")),
    ("config-wrong-type-int", "`seed: many`", LOAD_CFG, _cfg_text("seed: many\n")),
    ("config-wrong-type-bool", "`enabled: 1`", LOAD_CFG, _cfg_text("enabled: 1\n")),
    ("config-literal", "`mode: quick` (allowed: fast, exact)", LOAD_CFG,
     _cfg_text("mode: quick\n")),
    ("config-tuple-length", "`size: [752, 480, 3]`", LOAD_CFG,
     _cfg_text("size: [752, 480, 3]\n")),
    ("config-nan", "`lens: {limit_deg: .nan}`", LOAD_CFG, _cfg_text("lens: {limit_deg: .nan}\n")),
    ("config-huge-int-for-float", "`sigmas: [10**400]`", LOAD_CFG,
     _cfg_text(f"sigmas: [{10 ** 400}]\n")),
    ("config-bare-dict-gets-list", "`extra: [1, 2]` for a field annotated `dict`", LOAD_CFG,
     _cfg_text("extra: [1, 2]\n")),
    ("config-section-not-mapping", "`lens: EUCM` for a nested section", LOAD_CFG,
     _cfg_text("lens: EUCM\n")),
    ("config-top-level-list", "`[1, 2]`", LOAD_CFG, _cfg_text("[1, 2]\n")),
    ("config-not-utf8", "Latin-1 encoded", LOAD_CFG,
     _cfg_text("name: r\u00e4d\n".encode("latin-1"))),
    ("config-validate", "`seed: -1` (rejected by the dataclass's `validate()`)", LOAD_CFG,
     _cfg_text("seed: -1\n")),
    # ------------------------------------------------------------- tracks.npz (load_tracks)
    ("tracks-missing", "no file at the path", LOAD_TRACKS, _missing("tracks.npz")),
    ("tracks-empty-folder", "an empty folder", LOAD_TRACKS, _empty_dir),
    ("tracks-empty-file", "0 bytes", LOAD_TRACKS, _tracks_npz(blob=b"")),
    ("tracks-truncated", "valid file cut in half", LOAD_TRACKS,
     _tracks_npz(blob=TRACKS_BYTES[:len(TRACKS_BYTES) // 2])),
    ("tracks-flipped-byte", "one byte of `ray.npy`'s compressed data inverted", LOAD_TRACKS,
     _tracks_npz(blob=_flip_in_member(TRACKS_BYTES, "ray.npy"))),
    ("tracks-object-array", "`ray` saved as an object array (a pickle inside the npz)",
     LOAD_TRACKS, _tracks_npz(_set("ray", np.array([None], object)))),
    ("tracks-no-format", "`format` key removed", LOAD_TRACKS, _tracks_npz(_drop("format"))),
    ("tracks-model-file", "a model.npz renamed tracks.npz", LOAD_TRACKS,
     _tracks_npz(blob=MODEL_BYTES)),
    ("tracks-version-2", "`version = 2`", LOAD_TRACKS, _tracks_npz(_set("version", np.array(2)))),
    ("tracks-version-string", "`version = 'one'`", LOAD_TRACKS,
     _tracks_npz(_set("version", np.array("one")))),
    ("tracks-version-array", "`version = [1, 1]`", LOAD_TRACKS,
     _tracks_npz(_set("version", np.array([1, 1])))),
    ("tracks-missing-ray", "`ray` key removed", LOAD_TRACKS, _tracks_npz(_drop("ray"))),
    ("tracks-ray-nan", "one NaN ray component", LOAD_TRACKS, _tracks_npz(_with("ray", 4, np.nan))),
    ("tracks-ray-shape", "`ray` of shape (N, 2)", LOAD_TRACKS,
     _tracks_npz(lambda d: d.update(ray=d["ray"][:, :2]))),
    ("tracks-frame-float", "`frame` as float64 (values x.5)", LOAD_TRACKS,
     _tracks_npz(lambda d: d.update(frame=d["frame"] + 0.5))),
    ("tracks-frame-out-of-range", "a frame index 99 (F = 4)", LOAD_TRACKS,
     _tracks_npz(_with("frame", -1, 99))),
    ("tracks-camera-overflow", "camera index 2**40 as int64 (wrapped to 0 in int16 before)",
     LOAD_TRACKS, _tracks_npz(_with("camera", 0, 2 ** 40))),
    ("tracks-rows-differ", "`quality` one row short", LOAD_TRACKS,
     _tracks_npz(lambda d: d.update(quality=d["quality"][:-1]))),
    ("tracks-names-scalar", "`camera_names` a 0-d string", LOAD_TRACKS,
     _tracks_npz(_set("camera_names", np.array("cam0")))),
    ("tracks-timestamps-short", "F - 1 timestamps", LOAD_TRACKS,
     _tracks_npz(lambda d: d.update(timestamps=d["timestamps"][:-1]))),
    ("tracks-status-shape", "`frame_status` (2, 2) for F = 4, C = 2", LOAD_TRACKS,
     _tracks_npz(_set("frame_status", np.zeros((2, 2), np.int8)))),
    ("tracks-stats-not-json", "`stats_json = '{oops'`", LOAD_TRACKS,
     _tracks_npz(_set("stats_json", np.array("{oops")))),
    ("tracks-stats-not-object", "`stats_json = '[1]'`", LOAD_TRACKS,
     _tracks_npz(_set("stats_json", np.array("[1]")))),
    ("tracks-image-sizes-garbage", "`stats.image_sizes = 5`, then `check_tracks_match_rig`",
     _tracks_for_rig, _tracks_npz(_set("stats_json", np.array('{"image_sizes": 5}')))),
    # ------------------------------------------------ model.npz + rig.yaml (SparseModel.load)
    ("model-empty-folder", "an empty folder", LOAD_MODEL, _empty_dir),
    ("model-truncated", "model.npz cut in half", LOAD_MODEL,
     _model_npz(blob=MODEL_BYTES[:len(MODEL_BYTES) // 2])),
    ("model-tracks-file", "a tracks.npz renamed model.npz", LOAD_MODEL,
     _model_npz(blob=TRACKS_BYTES)),
    ("model-no-rig", "model.npz without rig.yaml", LOAD_MODEL, _model_npz(blob=MODEL_BYTES,
                                                                        rig=None)),
    ("model-rig-nan", "rig.yaml with `fx: .nan`", LOAD_MODEL,
     _model_npz(blob=MODEL_BYTES, rig=RIG_NAN)),
    ("model-version-2", "`version = 2`", LOAD_MODEL, _model_npz(_set("version", np.array(2)))),
    ("model-missing-points", "`points` key removed", LOAD_MODEL, _model_npz(_drop("points"))),
    ("model-points-shape", "`points` of shape (P, 3)", LOAD_MODEL,
     _model_npz(lambda d: d.update(points=d["points"][:, :3]))),
    ("model-points-nan", "a NaN point coordinate", LOAD_MODEL,
     _model_npz(_with("points", 0, np.nan))),
    ("model-obs-point-out-of-range", "an observation of point 99 (P = 6)", LOAD_MODEL,
     _model_npz(_with("obs_point", 0, 99))),
    ("model-obs-camera-out-of-range", "an observation by camera 5 (the rig has 2)", LOAD_MODEL,
     _model_npz(_with("obs_camera", 0, 5))),
    ("model-keyframe-out-of-range", "keyframe index -1", LOAD_MODEL,
     _model_npz(_with("keyframes", 0, -1))),
    ("model-point-cov-shape", "`point_cov` of shape (3, 3)", LOAD_MODEL,
     _model_npz(_set("point_cov", np.eye(3)))),
    ("model-names-scalar", "`frame_names` a 0-d string", LOAD_MODEL,
     _model_npz(_set("frame_names", np.array("x")))),
    ("model-meta-not-json", "`meta_json = '{'`", LOAD_MODEL,
     _model_npz(_set("meta_json", np.array("{")))),
    # issue 14: values validated, work bounded
    ("tracks-timestamps-nan", "a NaN timestamp", LOAD_TRACKS,
     _tracks_npz(_with("timestamps", 1, np.nan))),
    ("tracks-timestamps-decreasing", "timestamps 0, 0.05, 0, 0.15", LOAD_TRACKS,
     _tracks_npz(_with("timestamps", 2, 0.0))),
    ("tracks-duplicate-observation", "row 1 the same (frame, camera, track) as row 0",
     LOAD_TRACKS, _tracks_npz(_duplicate_row)),
    ("tracks-quality-nan", "a NaN quality", LOAD_TRACKS, _tracks_npz(_with("quality", 3, np.nan))),
    ("tracks-quality-range", "quality 7", LOAD_TRACKS, _tracks_npz(_with("quality", 3, 7.0))),
    ("tracks-zero-ray", "a zero-length ray (was a traceback in `intersect_rays`)", LOAD_TRACKS,
     _tracks_npz(_with("ray", slice(6, 9), 0.0))),
    ("tracks-zip-bomb", "a 0.1 MB npz whose `ray.npy` expands to 100 MB (was loaded: 2 GB of "
     "RAM for a 2 MB file)", LOAD_TRACKS, lambda tmp: _zip_bomb(tmp / "tracks.npz")),
    ("tracks-lying-header", "`frame.npy` declaring 10^12 rows, holding 24",
     LOAD_TRACKS, lambda tmp: _lying_header(tmp / "tracks.npz", TRACKS_ARRAYS)),
    ("model-rotation-nan", "a registered frame set with a NaN rotation (reached the COLMAP "
     "export)", LOAD_MODEL, _model_npz(_with("rig_from_world_R", 0, np.nan))),
    ("model-not-rotation", "a pose rotation 2 I", LOAD_MODEL,
     _model_npz(_with("rig_from_world_R", slice(0, 9), np.array([2, 0, 0, 0, 2, 0, 0, 0, 2.])))),
    ("model-point-zero", "a point [0, 0, 0, 0] (was a traceback in export json)", LOAD_MODEL,
     _model_npz(_with("points", slice(4, 8), 0.0))),
    ("model-timestamps-decreasing", "model timestamps not increasing", LOAD_MODEL,
     _model_npz(_with("timestamps", 1, -1.0))),
    ("model-position-partly-nan", "one NaN coordinate in a frame set's position (was taken as "
     "not registered: left out of the COLMAP export, exit 0)", LOAD_MODEL,
     _model_npz(_with("rig_from_world_t", 3, np.nan))),
    ("model-keyframe-unregistered", "a keyframe without a pose (NaN position)", LOAD_MODEL,
     _model_npz(_with("rig_from_world_t", slice(0, 3), np.nan))),
]

CASES += [(f"rig-yaml-{k}", what, LOAD_RIG, _rig_text(text)) for k, what, text in HOSTILE_YAML]
CASES += [(f"config-yaml-{k}", what, LOAD_CFG, _cfg_text(text)) for k, what, text in HOSTILE_YAML]
CASES += [(f"tracks-kind-{k}", what, LOAD_TRACKS, _file("tracks.npz", blob))
          for k, (what, blob) in NOT_AN_NPZ.items()]
CASES += [(f"model-kind-{k}", what, LOAD_MODEL, _model_npz(blob=blob))
          for k, (what, blob) in NOT_AN_NPZ.items()]


def case_message(reader: Callable, build: Callable[[Path], Path], tmp: Path) -> str:
    """The message `reader` gives for the input `build` makes, with `tmp` written as <tmp>."""
    try:
        reader(build(tmp))
    except MvbaError as e:
        return str(e).replace(str(tmp), "<tmp>")
    raise AssertionError("the reader accepted the bad input")


_ROW = re.compile(r"^\|\s*`([\w.-]+)`\s*\|(?:[^|]|\\\|)*\|\s*``\s(.*?)\s``\s*\|\s*(.*?)\s*\|\s*$")


def doc_messages() -> dict[str, str]:
    """{id: message} from the tables of docs/bad_inputs.md (see `doc_row` for the format)."""
    return {m.group(1): m.group(2).replace("\\|", "|") for m in _doc_rows()}


def doc_tests() -> dict[str, str]:
    """{id: the row's test column}."""
    return {m.group(1): m.group(3) for m in _doc_rows()}


def _doc_rows():
    for line in DOC.read_text(encoding="utf-8").splitlines():
        m = _ROW.match(line)
        if m:
            yield m


def _check_documented(case_id: str, msg: str) -> None:
    documented = doc_messages()
    row = doc_row(case_id, "...", msg)
    assert case_id in documented, (f"{case_id} has no row in {DOC}; add this one (or print all "
                                   f"with `python tests/test_fuzz_readers.py`):\n{row}")
    assert documented[case_id] == msg, (f"{case_id}: {DOC.name} says\n  {documented[case_id]}\n"
                                        f"the code says\n  {msg}")


def doc_row(case_id: str, what: str, msg: str, test: str = "test_bad_input_message") -> str:
    node = f"tests/test_fuzz_readers.py::{test}[{case_id}]"
    return f"| `{case_id}` | {what} | `` {msg.replace('|', chr(92) + '|')} `` | `{node}` |"


@pytest.mark.parametrize("case_id, what, reader, build", CASES, ids=[c[0] for c in CASES])
def test_bad_input_message(tmp_path, case_id, what, reader, build):
    msg = case_message(reader, build, tmp_path)
    assert "\n" not in msg and len(msg) < 1000, msg
    assert "<tmp>" in msg, f"{case_id}: the message does not name the file: {msg}"
    _check_documented(case_id, msg)


# =============================================================================== CLI cases

def _sim_config(tmp: Path, extra: str = "") -> str:
    small = ("kind: sequence\nframes: 2\nrig: {preset: mono1, width: 94, height: 60}\n"
             "world: {ground_size: 64, facade_size: 64, sky_size: 64, mountain_texture_width: 64, "
             "n_buildings: 1, n_objects: 1}\n")
    return str(_write(tmp, "sim.yaml", (small + extra).encode()))


def _readonly_out(tmp: Path) -> str:
    (tmp / "ro").mkdir()
    (tmp / "ro").chmod(0o555)
    return str(tmp / "ro" / "out")


def _rig_file(tmp: Path, text: str = RIG_TEXT, name: str = "rig.yaml") -> str:
    return str(_write(tmp, name, text.encode()))


def _sequence(tmp: Path) -> str:
    """A sequence folder with empty camera folders (no images)."""
    for cam in ("cam0", "cam1"):
        (tmp / "seq" / cam).mkdir(parents=True)
    return str(tmp / "seq")


CLI_CASES = [  # (id, bad input, argv builder)
    # ---------------------------------------------------------------------- mvba simulate
    ("cli-simulate-missing-config", "`mvba simulate nope.yaml OUT`",
     lambda tmp: ["simulate", str(tmp / "nope.yaml"), str(tmp / "out")]),
    ("cli-simulate-unknown-key", "`framez: 3` in CONFIG",
     lambda tmp: ["simulate", _sim_config(tmp, "framez: 3\n"), str(tmp / "out")]),
    ("cli-simulate-misspelled-key", "`render: {noise_sigm: 1}` in CONFIG",
     lambda tmp: ["simulate", _sim_config(tmp, "render: {noise_sigm: 1}\n"), str(tmp / "out")]),
    ("cli-simulate-wrong-type", "`rate_hz: fast` in CONFIG",
     lambda tmp: ["simulate", _sim_config(tmp, "rate_hz: fast\n"), str(tmp / "out")]),
    ("cli-simulate-bad-supersample", "`render: {supersample: 0}` in CONFIG",
     lambda tmp: ["simulate", _sim_config(tmp, "render: {supersample: 0}\n"),
                  str(tmp / "out")]),
    ("cli-simulate-bad-psf", "`render: {psf_sigma_px: -0.5}` in CONFIG",
     lambda tmp: ["simulate", _sim_config(tmp, "render: {psf_sigma_px: -0.5}\n"),
                  str(tmp / "out")]),
    ("cli-simulate-config-option-unknown-key", "`--config extra.yaml` holding `sed: 1`",
     lambda tmp: ["simulate", _sim_config(tmp), str(tmp / "out"), "--config",
                  str(_write(tmp, "extra.yaml", b"sed: 1\n"))]),
    ("cli-simulate-truncated-config", "CONFIG cut in the middle of a mapping",
     lambda tmp: ["simulate", str(_write(tmp, "sim.yaml", b"kind: sequence\nrig: {pres")),
                  str(tmp / "out")]),
    ("cli-simulate-rig-nan", "`rig: {file: rig.yaml}` whose `fx` is `.nan`",
     lambda tmp: ["simulate", _sim_config(tmp, f"rig: {{file: {_rig_file(tmp, RIG_NAN)}}}\n"),
                  str(tmp / "out")]),
    ("cli-simulate-output-exists", "OUT exists (not made by this config), no `--overwrite`",
     lambda tmp: ["simulate", _sim_config(tmp), str(_folder_named("out")(tmp))]),
    ("cli-simulate-output-not-writable", "OUT below a regular file",
     lambda tmp: ["simulate", _sim_config(tmp), str(_write(tmp, "a_file", b"x") / "out")]),
    ("cli-simulate-output-readonly", "OUT in a read-only folder (skipped when run as root)",
     lambda tmp: ["simulate", _sim_config(tmp), _readonly_out(tmp)]),
    # ------------------------------------------------------------------------- mvba track
    ("cli-track-missing-sequence", "SEQUENCE does not exist",
     lambda tmp: ["track", str(tmp / "nope"), "--rig", _rig_file(tmp), "--out", str(tmp / "o")]),
    ("cli-track-empty-folder", "SEQUENCE is an empty folder",
     lambda tmp: ["track", str(_empty_dir(tmp)), "--rig", _rig_file(tmp), "--out",
                  str(tmp / "o")]),
    ("cli-track-no-rig", "no `--rig` and no SEQUENCE/rig.yaml",
     lambda tmp: ["track", str(_empty_dir(tmp)), "--out", str(tmp / "o")]),
    ("cli-track-empty-camera-folder", "camera folders without images",
     lambda tmp: ["track", _sequence(tmp), "--rig", _rig_file(tmp), "--out", str(tmp / "o")]),
    ("cli-track-rig-nan", "`--rig` file whose `fx` is `.nan`",
     lambda tmp: ["track", _sequence(tmp), "--rig", _rig_file(tmp, RIG_NAN), "--out",
                  str(tmp / "o")]),
    ("cli-track-truncated-rig", "`--rig` file cut after a third",
     lambda tmp: ["track", _sequence(tmp), "--rig", _rig_file(tmp, RIG_TEXT[:len(RIG_TEXT) // 3]),
                  "--out", str(tmp / "o")]),
    ("cli-track-config-unknown-key", "`--config` holding `max_features: 3`",
     lambda tmp: ["track", _sequence(tmp), "--rig", _rig_file(tmp), "--out", str(tmp / "o"),
                  "--config", str(_write(tmp, "track.yaml", b"max_features: 3\n"))]),
    ("cli-track-config-bad-warp", "`--config` holding `klt: {template_warp: perspective}`",
     lambda tmp: ["track", _sequence(tmp), "--rig", _rig_file(tmp), "--out", str(tmp / "o"),
                  "--config", str(_write(tmp, "track.yaml",
                                         b"klt: {template_warp: perspective}\n"))]),
    ("cli-track-config-bad-image-blur", "`--config` holding `klt: {image_blur_px: -1}`",
     lambda tmp: ["track", _sequence(tmp), "--rig", _rig_file(tmp), "--out", str(tmp / "o"),
                  "--config", str(_write(tmp, "track.yaml", b"klt: {image_blur_px: -1}\n"))]),
    ("cli-track-config-image-blur-word", "`--config` holding `klt: {image_blur_px: auto}`",
     lambda tmp: ["track", _sequence(tmp), "--rig", _rig_file(tmp), "--out", str(tmp / "o"),
                  "--config", str(_write(tmp, "track.yaml", b"klt: {image_blur_px: auto}\n"))]),
    ("cli-track-image-blur-rig-unmeasured",
     "`--config` holding `klt: {image_blur_px: rig}` with a rig.yaml without `image_blur_px`",
     lambda tmp: ["track", _sequence(tmp), "--rig", _rig_file(tmp), "--out", str(tmp / "o"),
                  "--config", str(_write(tmp, "track.yaml", b"klt: {image_blur_px: rig}\n"))]),
]


def cli_message(argv: Callable[[Path], list[str]], tmp: Path) -> tuple[int, str]:
    code, err = run_cli(argv(tmp), warnings=False)
    return code, err.strip().replace(str(tmp), "<tmp>")


@pytest.mark.parametrize("case_id, what, argv", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_cli_bad_input(tmp_path, case_id, what, argv):
    """The CLI turns each bad input into one line `mvba: error: ...` and exit code 1."""
    pytest.importorskip(f"cli.{case_id.split('-')[1]}")
    if case_id.endswith("readonly") and hasattr(os, "geteuid") and os.geteuid() == 0:
        pytest.skip("root can write into read-only folders")
    code, line = cli_message(argv, tmp_path)
    assert code == 1, f"exit code {code}, stderr: {line}"
    assert line.startswith("mvba: error: ") and "\n" not in line, line
    _check_documented(case_id, line)


def test_doc_lists_no_stale_cases():
    """Every row of docs/bad_inputs.md that names a test of this file still has its case."""
    ours = {c[0] for c in CASES} | {c[0] for c in CLI_CASES}
    stale = [k for k, test in doc_tests().items()
             if "test_fuzz_readers.py" in test and k not in ours]
    assert not stale, f"rows of {DOC.name} without a case in this file: {stale}"


if __name__ == "__main__":  # print the doc's table rows for every case of this file
    with tempfile.TemporaryDirectory() as d:
        for case_id, what, reader, build in CASES:
            (Path(d) / case_id).mkdir()
            try:
                msg = case_message(reader, build, Path(d) / case_id)
            except BaseException as e:  # noqa: BLE001 - a helper: show what happened instead
                msg = f"NOT AN MvbaError: {type(e).__name__}: {e}"
            print(doc_row(case_id, what, msg))
        for case_id, what, argv in CLI_CASES:
            (Path(d) / case_id).mkdir()
            code, line = cli_message(argv, Path(d) / case_id)
            print(doc_row(case_id, what, line if code == 1 else f"EXIT {code}: {line}",
                          "test_cli_bad_input"))


# ================================================= more readers (issue 14: "every reader")
def _target_bytes(name: str) -> bytes:
    return (REPO / "configs" / "targets" / name).read_bytes()


TARGET_BYTES = [_target_bytes(n) for n in ("chessboard.yaml", "charuco.yaml",
                                           "aprilgrid_6x6.yaml")]


@FUZZ
@given(st.data())
def test_fuzz_target_yaml(data):
    """A damaged board description (`--target`): a `Target` with positive sizes and finite
    corner coordinates, or one `MvbaError` naming the file."""
    from mvba.calibration.target import load_target

    blob = data.draw(damaged_bytes(data.draw(st.sampled_from(TARGET_BYTES))))
    with tempfile.TemporaryDirectory() as tmp:
        t = expect_clean(load_target, _write(Path(tmp), "target.yaml", blob))
    if t is not None:
        assert t.describe()


def _timestamps_text() -> bytes:
    return "".join(f"{0.1 * i:.6f}\n" for i in range(20)).encode()


@FUZZ
@given(st.data())
def test_fuzz_timestamps(data):
    """A damaged timestamps.txt of 20 frame sets: 20 finite times, or one `InputError`."""
    from mvba.io.images import read_timestamps

    blob = data.draw(damaged_bytes(_timestamps_text()))
    with tempfile.TemporaryDirectory() as tmp:
        ts = expect_clean(lambda p: read_timestamps(p, 20), _write(Path(tmp), "timestamps.txt",
                                                                     blob))
    if ts is not None:
        assert ts.shape == (20,)


def _exported_rig_file(fmt: str) -> tuple[str, bytes]:
    """The file of `make_rig()` exported as `fmt` (name, bytes)."""
    from mvba.rig_io import export_rig

    name = {"kalibr": "camchain.yaml", "basalt": "calibration.json"}[fmt]
    with tempfile.TemporaryDirectory() as tmp:
        export_rig(make_rig(), fmt, Path(tmp) / name)
        return name, (Path(tmp) / name).read_bytes()


RIG_FILES = {fmt: _exported_rig_file(fmt) for fmt in ("kalibr", "basalt")}


@settings(FUZZ, max_examples=100)
@given(st.data(), st.sampled_from(sorted(RIG_FILES)))
def test_fuzz_rig_import(data, fmt):
    """A damaged Kalibr camchain or Basalt calibration (`mvba rig import`): a usable rig
    (`check_rig`), or one `MvbaError` naming the file."""
    from mvba.rig_io import import_rig

    name, valid = RIG_FILES[fmt]
    blob = data.draw(damaged_bytes(valid))
    with tempfile.TemporaryDirectory() as tmp:
        result = expect_clean(lambda p: import_rig(fmt, [p]), _write(Path(tmp), name, blob))
    if result is not None:
        check_rig(result.rig)


def _exported_rig_files(fmt: str) -> dict[str, bytes]:
    """The files `export_rig(make_rig(), fmt)` writes: COLMAP rig_config.json + cameras.txt,
    ROS one camera_info YAML per camera ({name: bytes})."""
    from mvba.rig_io import export_rig

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / ("ros" if fmt == "ros" else "rig_config.json")
        export_rig(make_rig(), fmt, out)
        folder = out if fmt == "ros" else out.parent
        return {p.name: p.read_bytes() for p in sorted(folder.iterdir())
                if p.is_file() and not p.name.startswith(".")}      # not the output marker


FOREIGN_RIG_FILES = {fmt: _exported_rig_files(fmt) for fmt in ("colmap", "ros")}


@settings(FUZZ, max_examples=100)
@given(st.data(), st.sampled_from(sorted(FOREIGN_RIG_FILES)))
def test_fuzz_rig_import_colmap_and_ros(data, fmt):
    """A damaged COLMAP rig (rig_config.json or its cameras.txt) or ROS camera_info file
    (`mvba rig import --format colmap|ros`): a usable rig, or one `MvbaError` naming a file."""
    from mvba.rig_io import import_rig

    files = dict(FOREIGN_RIG_FILES[fmt])
    damaged = data.draw(st.sampled_from(sorted(files)))
    files[damaged] = data.draw(damaged_bytes(files[damaged]))
    with tempfile.TemporaryDirectory() as tmp:
        for name, blob in files.items():
            _write(Path(tmp), name, blob)
        if fmt == "ros":
            paths = [Path(tmp) / n for n in sorted(files)]
            read = lambda p: import_rig("ros", paths)                       # noqa: E731
        else:
            read = lambda p: import_rig("colmap", [p],                      # noqa: E731
                                        colmap_cameras=Path(tmp) / "cameras.txt")
        result = expect_clean(read, Path(tmp) / damaged)
    if result is not None:
        check_rig(result.rig)


def _gnss_text() -> bytes:
    from mvba.geo import LocalTangentFrame, format_gnss

    ts = 100.0 + 0.1 * np.arange(12)
    enu = np.c_[np.arange(12.0), 0.5 * np.arange(12.0), np.full(12, 30.0)]
    llh = LocalTangentFrame(48.137, 11.575, 520.0).crs_from_enu(enu)
    return format_gnss(ts, llh, np.tile([0.02, 0.02, 0.04], (12, 1))).encode()


GNSS_BYTES = _gnss_text()


@FUZZ
@given(st.data())
def test_fuzz_gnss_csv(data):
    """A damaged gnss.csv (`mvba georeference --gnss`): fixes with finite ENU positions,
    positive sigmas and increasing times, or one `MvbaError` naming the file."""
    from mvba.geo import read_gnss

    blob = data.draw(damaged_bytes(GNSS_BYTES))
    with tempfile.TemporaryDirectory() as tmp:
        g = expect_clean(read_gnss, _write(Path(tmp), "gnss.csv", blob))
    if g is not None:
        assert np.isfinite(g.enu).all() and (g.sigma_enu > 0).all()
        assert (np.diff(g.timestamps) > 0).all()


def _bag_files(ros1: bool) -> dict[str, bytes]:
    """A ROS 1 bag (one file) or a ROS 2 bag (a folder: metadata.yaml + sqlite3 database) of two
    cameras' mono8 images (3 frame sets of 16 x 12 px): {file name: bytes}."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    t = ts.types
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / ("run.bag" if ros1 else "run")
        if ros1:
            from rosbags.rosbag1 import Writer
            writer = Writer(path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer
            writer = Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3)
        with writer:
            conns = {c: writer.add_connection(f"/{c}/image_raw", "sensor_msgs/msg/Image",
                                              typestore=ts) for c in ("cam0", "cam1")}
            for i in range(3):
                for k, (cam, conn) in enumerate(conns.items()):
                    stamp = 10**9 + i * 10**8
                    stamp_msg = t["builtin_interfaces/msg/Time"](sec=1, nanosec=i * 10**8)
                    header = (t["std_msgs/msg/Header"](seq=i, stamp=stamp_msg, frame_id=cam)
                              if ros1 else t["std_msgs/msg/Header"](stamp=stamp_msg,
                                                                    frame_id=cam))
                    img = np.full((12, 16), 40 * i + k, np.uint8)
                    msg = t["sensor_msgs/msg/Image"](header=header, height=12, width=16,
                                                     encoding="mono8", is_bigendian=0,
                                                     step=16, data=img.ravel())
                    writer.write(conn, stamp, serialize(msg, "sensor_msgs/msg/Image"))
        if ros1:
            return {path.name: path.read_bytes()}
        return {p.name: p.read_bytes() for p in sorted(path.iterdir())}


BAG_FILES = {"ros1": _bag_files(ros1=True), "ros2": _bag_files(ros1=False)}


@settings(FUZZ, max_examples=60)
@given(st.data(), st.sampled_from(sorted(BAG_FILES)))
def test_fuzz_ros_bags(data, kind):
    """A damaged ROS 1 bag, or a ROS 2 bag folder with a damaged metadata.yaml or database
    (`mvba track` / `mvba run` SEQUENCE): its frame sets with images of the stated size, or one
    `MvbaError` naming the bag; never another exception."""
    from mvba.io.images import open_sequence

    files = dict(BAG_FILES[kind])
    damaged = data.draw(st.sampled_from(sorted(files)))
    files[damaged] = data.draw(damaged_bytes(files[damaged]))

    def read(path):
        seq = open_sequence(path, ["cam0", "cam1"], allow_missing_frames=True, prefetch=0)
        for _, frames in seq.frames():
            for f in frames:
                assert f.image is None or f.image.shape[:2] == (12, 16)
        return seq

    with tempfile.TemporaryDirectory() as tmp:
        if kind == "ros1":
            bag = _write(Path(tmp), "run.bag", files["run.bag"])
        else:
            bag = Path(tmp) / "run"
            bag.mkdir()
            for name, blob in files.items():
                _write(bag, name, blob)
        expect_clean(read, bag)
