"""Demo I/O: converters from the real recordings, the world-frame convention, demo-v1 files, validation, --frames,
--export-demo / --render-demo / --list-demos, restricted unpickling, GRAB/ARCTIC error paths, corrupted files.

The measurements the issue asks for print as JSON lines with `pytest tests/test_demos.py -k measurements -s`."""

import contextlib
import functools
import io
import json
import os
import pickle
import subprocess
import sys
import tempfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import quasisim_transfer as qt

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SOURCES = {"dexmv": "dexmv_relocate_mustard", "taco": "taco/20231104_017.pkl",
           "mediapipe": "mediapipe_hand/human_joint_right.pkl"}


@functools.cache
def _real(name: str) -> qt.Demo:
    return qt.load_demo(str(qt.pathlib.Path(ROOT).parent / "shared" / "data" / SOURCES[name]))


def _posed_vertices(demo):
    return np.einsum("tij,vj->tvi", qt.quat_to_mat_np(demo.object_quat), demo.object_vertices) + \
        demo.object_pos[:, None]


def point_triangle_distance(p, tri, chunk=1024):
    """Unsigned distance from points p (N, 3) to the nearest triangle of tri (F, 3, 3): the closest point on each
    triangle by barycentric region tests (Ericson, Real-Time Collision Detection 5.1.5), minimum over triangles."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac = b - a, c - a
    out = np.empty(len(p))
    for s in range(0, len(p), chunk):
        x = p[s:s + chunk, None, :]
        ap, bp, cp = x - a, x - b, x - c
        d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
        d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
        d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
        va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
        with np.errstate(divide="ignore", invalid="ignore"):
            denom = va + vb + vc
            q = a + (vb / denom)[..., None] * ab + (vc / denom)[..., None] * ac  # interior of the face
            e_ab = a + (d1 / (d1 - d3))[..., None] * ab
            e_ac = a + (d2 / (d2 - d6))[..., None] * ac
            e_bc = b + ((d4 - d3) / ((d4 - d3) + (d5 - d6)))[..., None] * (c - b)
        regions = [((d1 <= 0) & (d2 <= 0), a + 0 * q), ((d3 >= 0) & (d4 <= d3), b + 0 * q),
                   ((d6 >= 0) & (d5 <= d6), c + 0 * q), ((vc <= 0) & (d1 >= 0) & (d3 <= 0), e_ab),
                   ((vb <= 0) & (d2 >= 0) & (d6 <= 0), e_ac), ((va <= 0) & (d4 >= d3) & (d5 >= d6), e_bc)]
        for mask, value in reversed(regions):
            q = np.where(mask[..., None], value, q)
        out[s:s + chunk] = np.linalg.norm(q - x, axis=-1).min(1)
    return out


def test_point_triangle_distance_against_dense_samples():
    mesh = qt.trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    p = np.random.default_rng(0).normal(size=(40, 3)) * 0.05
    exact = point_triangle_distance(p, mesh.triangles)
    dense = np.linalg.norm(p[:, None] - mesh.sample(100000, seed=0)[None], axis=-1).min(1)  # seeded: not flaky
    assert np.all(exact <= dense + 1e-9) and np.abs(exact - dense).max() < 2e-4


@pytest.mark.parametrize("name", ["dexmv", "taco"])
def test_real_clip_world_frame(name):
    d = _real(name)
    qt.validate_demo(d)
    low = _posed_vertices(d)[..., 2].min(1)
    assert abs(low[0]) < 0.015, "object rests on the support z = 0 at frame 0"
    assert low.max() > 0.15, "both clips lift the object well above the table"
    assert d.hand_keypoints[..., 2].min() > -0.02, "the hand never goes through the table"
    assert np.linalg.norm(d.object_pos[0, :2]) < 0.02, "the resting object is above the world origin"


def test_real_clip_measurements():
    """Fingertip-to-object-surface distance in holding frames (object lifted > 2 cm) and bone lengths, per clip."""
    report = {}
    for name in ("dexmv", "taco", "mediapipe"):
        d = _real(name)
        bones = np.median(qt.bone_lengths(d.hand_keypoints), 0).astype(np.float64) * 1000
        row = {"frames": d.num_frames, "hand_length_cm": round(qt.hand_length(d.hand_keypoints) * 100, 1),
               "bone_median_mm": np.round(bones, 1).tolist()}
        assert 150 <= row["hand_length_cm"] * 10 <= 220, "an adult hand: wrist to middle tip 15-22 cm"
        assert np.all((bones > 10) & (bones < 115)), "every bone between 1 and 11.5 cm"
        if d.has_object:
            low = _posed_vertices(d)[..., 2].min(1)
            hold = np.nonzero(low > 0.02)[0][::2]  # every other holding frame keeps the test in seconds
            R = qt.quat_to_mat_np(d.object_quat[hold])
            tips = np.einsum("tji,tkj->tki", R, d.hand_keypoints[hold][:, list(qt.FINGERTIPS)]
                             - d.object_pos[hold, None])
            dist = point_triangle_distance(tips.reshape(-1, 3), d.object_vertices[d.object_faces]).reshape(-1, 5) * 100
            nearest3 = np.sort(dist, 1)[:, :3]
            row.update(holding_frames_measured=len(hold),
                       tip_dist_cm_p10_p50_p90=np.round(np.percentile(dist, [10, 50, 90]), 2).tolist(),
                       tip_dist_cm_median_per_finger=np.round(np.median(dist, 0), 2).tolist(),
                       nearest3_tips_cm_p50_p90_max=np.round([*np.percentile(nearest3, [50, 90]), nearest3.max()],
                                                             2).tolist())
            assert np.percentile(dist, 90) < 2.5, "fingertips lie within ~2 cm of the surface while holding"
            assert nearest3.max() < 2.5
        report[name] = row
        print(json.dumps({name: row}))
    # the vertex-ring TACO keypoints against the MANO-fitted DexMV clip, bone by bone
    ratio = np.array(report["taco"]["bone_median_mm"]) / np.array(report["dexmv"]["bone_median_mm"])
    print(json.dumps({"taco_over_dexmv_bone_ratio": np.round(ratio, 2).tolist()}))
    assert np.all((ratio > 0.5) & (ratio < 1.6))


def test_taco_keypoints_follow_the_mesh():
    """The vertex-ring keypoints ride on the skin, so bone lengths stay nearly constant while the fingers flex (the
    worst, the little finger's middle phalanx, varies by ~20%: a ring at a fixed geodesic distance slides at a flexed
    joint; MediaPipe's own estimates vary by up to 16%)."""
    d = _real("taco")
    b = qt.bone_lengths(d.hand_keypoints)
    cv = b.std(0) / b.mean(0)
    assert np.median(cv) < 0.05 and cv.max() < 0.25
    tips = d.hand_keypoints[:, list(qt.FINGERTIPS)]
    assert np.allclose(tips, d.hand_points[:, list(qt.MANO_TIP_VERTICES)])


def test_mediapipe_is_hand_only():
    d = _real("mediapipe")
    assert not d.has_object and d.num_frames == 621 and d.hand_points is None


def test_save_load_roundtrip_and_frames(tmp_path):
    d = _real("taco")
    path = str(tmp_path / "sub" / "taco.npz")
    qt.save_demo(d, path)
    assert os.listdir(tmp_path / "sub") == ["taco.npz"], "written atomically, no temporary left behind"
    back = qt.load_demo(path)
    for k in ("hand_keypoints", "hand_points", "object_pos", "object_quat", "object_vertices", "object_faces"):
        np.testing.assert_array_equal(getattr(back, k), getattr(d, k))
    assert back.source == d.source and back.fps == d.fps
    w = qt.load_demo(path, frames="10:-6")
    assert w.num_frames == d.num_frames - 16
    np.testing.assert_array_equal(w.object_pos, d.object_pos[10:-6])
    assert qt.load_demo(path, frames=":20").num_frames == 20


@pytest.mark.parametrize("frames", ["5", "a:b", "1:2:3", "10:11", "200:", "-1:"])
def test_bad_frames(frames):
    with pytest.raises(qt.InputError, match="--frames"):
        qt.parse_frames(frames, 146)


def _run_main(**kw):
    """main() in-process: (exit code, stderr text)."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            qt.main(qt.Args(**kw))
            code = 0
        except SystemExit as e:
            code = e.code
    return code, err.getvalue()


def test_cli_export_list_and_render(tmp_path):
    out = str(tmp_path / "w.npz")
    data = str(qt.pathlib.Path(ROOT).parent / "shared" / "data" / SOURCES["dexmv"])
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        qt.main(qt.Args(demo=data, frames="60:80", export_demo=out))
    assert json.loads(printed.getvalue().strip().splitlines()[-1])["frames"] == 20
    assert qt.load_demo(out).num_frames == 20
    r = subprocess.run([sys.executable, "quasisim_transfer.py", "--demo", str(tmp_path / "missing.npz")], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "missing.npz" in r.stderr and "Traceback" not in r.stderr
    code, _ = _run_main(list_demos=True)
    assert code == 0
    listed = qt.list_demos()
    assert "synthetic:lift:box" in listed["synthetic"] and len(listed["real"]) == 3
    video = str(tmp_path / "w.mp4")
    qt.render_demo(qt.load_demo(out, frames="0:4"), video, robot_frames=qt.load_demo(out).hand_keypoints[:4])
    assert os.path.getsize(video) > 1000 and not [f for f in os.listdir(tmp_path) if "tmp" in f]


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


def test_pickle_that_asks_for_code_is_refused(tmp_path):
    marker = str(tmp_path / "pwned")
    evil = tmp_path / "evil.pkl"
    evil.write_bytes(pickle.dumps({"hand_verts": _Evil(marker)}))
    code, err = _run_main(demo=str(evil))
    assert code == 2 and "evil.pkl" in err and "mkdir" in err
    assert not os.path.exists(marker)
    npy = tmp_path / "evil.npy"
    np.save(npy, np.array([_Evil(marker)], dtype=object), allow_pickle=True)
    with pytest.raises(qt.InputError, match="refuses"):
        qt._load_npy_restricted(str(npy))
    assert not os.path.exists(marker)


def test_grab_and_arctic_need_smplx_and_mano(tmp_path, monkeypatch):
    monkeypatch.delenv("MANO_DIR", raising=False)
    grab = tmp_path / "grab" / "s1" / "mug_drink_1.npz"
    grab.parent.mkdir(parents=True)
    np.savez(grab, rhand=np.array({"params": {}}, dtype=object), object=np.array({}, dtype=object),
             framerate=np.array(120.0))
    code, err = _run_main(demo=str(grab))
    assert code == 2 and "GRAB" in err and "MANO" in err and "mug_drink_1.npz" in err
    arctic = tmp_path / "raw_seqs" / "s01" / "box_grab_01.mano.npy"
    arctic.parent.mkdir(parents=True)
    np.save(arctic, np.array({"right": {}}, dtype=object), allow_pickle=True)
    with pytest.raises(qt.InputError, match="ARCTIC.*MANO"):
        qt.load_demo(str(arctic))
    (tmp_path / "mano").mkdir()
    (tmp_path / "mano" / "MANO_RIGHT.pkl").write_bytes(b"")
    if qt.importlib.util.find_spec("smplx") is None:
        with pytest.raises(qt.InputError, match="smplx"):
            qt.load_demo(str(arctic), mano_dir=str(tmp_path / "mano"))


# ---- corrupted demo files: every corruption exits 2 with a message naming the file, nothing written -------------

@functools.lru_cache(maxsize=1)
def _base_arrays() -> dict:
    d = qt.window_demo(_real("taco"), slice(0, 12), "0:12")
    return {"format": np.array("demo-v1"), "fps": np.array(30.0), "source": np.array(d.source),
            "hand_keypoints": d.hand_keypoints, "hand_points": d.hand_points, "object_pos": d.object_pos,
            "object_quat": d.object_quat, "object_vertices": d.object_vertices, "object_faces": d.object_faces}


FLOAT_KEYS = ("hand_keypoints", "hand_points", "object_pos", "object_quat", "object_vertices")


@st.composite
def corruptions(draw):
    a = {k: v.copy() for k, v in _base_arrays().items()}
    kind = draw(st.sampled_from(["drop", "extra", "reshape", "nonfinite", "quat", "hand_scale", "faces", "mesh",
                                 "format", "fps", "dtype", "object_array", "truncate", "garbage"]))
    raw = None
    if kind == "drop":
        del a[draw(st.sampled_from(["format", "fps", "hand_keypoints", "source", "object_pos", "object_faces"]))]
    elif kind == "extra":
        a[draw(st.sampled_from(["joints", "object_scale", "hand_pose"]))] = np.zeros(3)
    elif kind == "reshape":
        k = draw(st.sampled_from(FLOAT_KEYS + ("object_faces",)))
        # one face fewer is still a mesh: faces are only cut in width
        cut = draw(st.sampled_from(["last", "flat"] if k == "object_faces" else ["last", "first", "flat"]))
        a[k] = a[k][..., :-1] if cut == "last" else a[k][:-1] if cut == "first" else a[k].reshape(-1)
        if k == "object_vertices" and cut == "first":  # dropping a vertex leaves faces that point past the end
            a[k] = a[k][:0]
    elif kind == "nonfinite":
        k = draw(st.sampled_from(FLOAT_KEYS))
        flat = a[k].reshape(-1)
        flat[draw(st.integers(0, flat.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    elif kind == "quat":
        a["object_quat"][draw(st.integers(0, 11))] *= draw(st.sampled_from([0.0, 0.9, 1.01, 2.0, 100.0]))
    elif kind == "hand_scale":
        a["hand_keypoints"] = a["hand_keypoints"] * draw(st.sampled_from([0.001, 0.01, 0.3, 2.5, 10.0, 1000.0]))
    elif kind == "faces":
        a["object_faces"][draw(st.integers(0, len(a["object_faces"]) - 1)), draw(st.integers(0, 2))] = \
            draw(st.sampled_from([-1, len(a["object_vertices"]), 10**6]))
    elif kind == "mesh":
        which = draw(st.sampled_from(["no_faces", "no_vertices", "degenerate", "huge"]))
        if which == "no_faces":
            a["object_faces"] = a["object_faces"][:0]
        elif which == "no_vertices":
            a["object_vertices"], a["object_faces"] = a["object_vertices"][:0], a["object_faces"][:0]
        elif which == "degenerate":
            a["object_faces"][:] = a["object_faces"][:, :1]
        else:
            a["object_vertices"] = a["object_vertices"] * 1000.0
    elif kind == "format":
        a["format"] = np.array(draw(st.sampled_from(["demo-v2", "", "npz"])))
    elif kind == "fps":
        a["fps"] = np.array(draw(st.sampled_from([0.0, -30.0, np.nan, np.inf, 1e6])))
    elif kind == "dtype":
        k = draw(st.sampled_from(["hand_keypoints", "object_faces", "object_pos"]))
        a[k] = a[k].astype(np.float32) if k == "object_faces" else (a[k] * 1000).astype(np.int64)
    elif kind == "object_array":
        a["hand_keypoints"] = np.array([a["hand_keypoints"]] + [None], dtype=object)
    buf = io.BytesIO()
    np.savez(buf, **a)
    raw = buf.getvalue()
    if kind == "truncate":
        raw = raw[: draw(st.integers(0, len(raw) - 100))]
    elif kind == "garbage":
        raw = draw(st.binary(min_size=0, max_size=200))
    return kind, raw


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(corruptions())
def test_corrupted_demo_files_exit_2(case):
    kind, raw = case
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "bad.npz")
        with open(path, "wb") as f:
            f.write(raw)
        out = os.path.join(tmp, "out.npz")
        code, err = _run_main(demo=path, export_demo=out)
        assert code == 2, (kind, err)
        assert "bad.npz" in err and err.startswith("error: "), (kind, err)
        assert err.count("\n") == 1, f"one line: {err!r}"
        assert not os.path.exists(out)


def test_unknown_inputs_exit_2(tmp_path):
    for spec, needle in [("synthetic:fly:box", "fly"), ("synthetic:lift:teapot", "teapot"), ("synthetic:lift", "TASK"),
                         (str(tmp_path), "DexMV"), (str(tmp_path / "x.txt"), "x.txt")]:
        if spec.endswith("x.txt"):
            (tmp_path / "x.txt").write_text("hi")
        code, err = _run_main(demo=spec)
        assert code == 2 and needle in err, (spec, err)


def test_left_hand_clip_is_mirrored_into_a_right_hand_consistently():
    """A left-hand clip (the DexMV clip mirrored by hand) comes back as the original right hand, and the object's
    world-space surface follows the same reflection, so hand-object contact is preserved."""
    right = _real("dexmv")
    flip = np.array([1.0, -1.0, 1.0], np.float32)
    left = qt.Demo(**dict(right.__dict__, hand_keypoints=right.hand_keypoints * flip))
    assert qt.left_hand_fraction(right.hand_keypoints) < 0.05
    assert qt.left_hand_fraction(left.hand_keypoints) > 0.95
    mirrored = qt.as_right_hand(left)
    np.testing.assert_allclose(mirrored.hand_keypoints, right.hand_keypoints)
    qt.validate_demo(mirrored)
    world = _posed_vertices(mirrored)
    np.testing.assert_allclose(world, _posed_vertices(right) * flip, atol=1e-5)
    assert qt.left_hand_fraction(_real("taco").hand_keypoints) < 0.05  # the TACO sample is a left hand, mirrored
