"""Videos of a run (`bioimp.video`): what the frames draw, what the files hold, what is refused.

Rendering needs an OpenGL context: EGL (``MUJOCO_GL`` unset or ``egl``; the Debian packages
libegl1, libegl-mesa0 and libgl1-mesa-dri, Mesa's software rasteriser, no GPU). The encoder is
the ``video`` extra (imageio-ffmpeg, in the ``test`` extra). Sizes are tiny and runs short: a
frame of 64 x 48 pixels, 0.1 s of closed loop.
"""

import os
import sys

import mujoco
import numpy as np
import pyarrow as pa
import pytest

import bioimp
from bioimp import adaptation, cli, video
from bioimp.errors import BioimpError

N_STEPS = 200  # 0.1 s at 2000 Hz
EVERY = 10  # a trace sample every 5 ms
POSTURE = np.array([0.0, -0.55, 0.0, 0.75, 0.0, 1.26, 0.0])  # rad
# mjvGeom keeps sizes and orientations in float32: 1e-5 is ~80 float32 ulps
GEOM_FLOAT32_RTOL = 1e-5
# central differences of the site position at h = 1e-6 rad: truncation ~h^2, rounding
# ~1e-16 / 1e-6 = 1e-10 m/rad against a Jacobian of order 0.1-1 m/rad
FD_JACOBIAN_ATOL = 1e-8
FD_STEP = 1e-6


@pytest.fixture(scope="module")
def model():
    return bioimp.robots.load("baxter_left")


@pytest.fixture(scope="module")
def run(model):
    """0.1 s holding a posture while a sideways force ramps up at the hand."""
    gains = adaptation.paper("sawing", 7)
    force = np.zeros((N_STEPS, 3))
    force[:, 1] = np.linspace(0.0, 20.0, N_STEPS)  # N, zero at the start
    result = bioimp.simulate(
        model,
        POSTURE,
        gains,
        n_steps=N_STEPS,
        backend="mujoco",
        force=force,
        trace_every=EVERY,
    )
    times = np.arange(N_STEPS // EVERY) * EVERY * float(model.opt.timestep)
    return video.clip(
        model,
        result.traces,
        times,
        k_range=video.gains_k_range(gains),
        duration=N_STEPS * float(model.opt.timestep),
        wrench=force[::EVERY],
        title="test",
    )


@pytest.mark.parametrize(
    "fps, speed, width, height",
    [(40.0, 0.5, 64, 48), (60.0, 2.0, 48, 32)],
)
def test_the_video_holds_the_frames_size_and_duration_of_its_options(
    run, tmp_path, fps, speed, width, height
):
    options = video.VideoOptions(
        fps=fps, speed=speed, width=width, height=height, strip_frames=3
    )
    paths = video.write(run, tmp_path, options)
    assert paths == [str(tmp_path / "video.mp4"), str(tmp_path / "frames.png")]
    want = round(run.duration / speed * fps)  # 0.1 s at 1/speed, fps frames a second
    assert want == options.n_frames(run.duration) and want > 1
    got = video.read_back(tmp_path / "video.mp4")
    assert got["frames"] == want
    assert got["size"] == (width, height)
    assert got["fps"] == pytest.approx(fps)
    assert got["duration"] == pytest.approx(want / fps, abs=0.5 / fps)
    from PIL import Image

    with Image.open(tmp_path / "frames.png") as strip:
        assert strip.size == (3 * width, height)
    assert sorted(os.listdir(tmp_path)) == [
        "frames.png",
        "video.mp4",
    ]  # no temporary left


def _fd_jacobian(model, q, site):
    """The site's translational Jacobian by central differences of its position."""
    data = mujoco.MjData(model)
    cols = []
    for j in range(model.nq):
        pos = []
        for sign in (1.0, -1.0):
            data.qpos[:] = q
            data.qpos[j] += sign * FD_STEP
            mujoco.mj_kinematics(model, data)
            pos.append(data.site_xpos[site].copy())
        cols.append((pos[0] - pos[1]) / (2 * FD_STEP))
    return np.stack(cols, axis=1)


def test_the_ellipsoid_axes_are_the_eigen_decomposition_of_the_end_point_stiffness(
    model, run, monkeypatch
):
    k = np.array([60.0, 150.0, 20.0, 90.0, 5.0, 40.0, 12.0])  # N m/rad, spread
    q = POSTURE + np.array([0.3, 0.2, -0.2, 0.4, 0.1, -0.3, 0.2])
    state = video.Clip(
        model=model,
        times=np.array([0.0]),
        q=q[None],
        x_r=q[None],
        k=k[None],
        duration=0.1,
        k_range=(2.0, 200.0),
    )
    site = bioimp.robots.end_effector_site(model)
    jac = _fd_jacobian(model, q, site)
    data = mujoco.MjData(model)
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    jacp = np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jacp, None, site)
    np.testing.assert_allclose(jacp, jac, atol=FD_JACOBIAN_ATOL)
    # the oracle: (J K^-1 J^T)^-1 from the finite-difference Jacobian
    stiffness = np.linalg.inv(jac @ np.diag(1.0 / k) @ jac.T)
    values, vectors = np.linalg.eigh(stiffness)
    with video.Frames(state, 64, 48) as frames:
        index, radii, axes, drawn_k = frames.scene_at(0)["ellipsoid"]
        scale = frames.scales.ellipsoid_m_per_n_m
        geom = frames.renderer.scene.geoms[index]
        assert geom.type == mujoco.mjtGeom.mjGEOM_ELLIPSOID
        np.testing.assert_allclose(drawn_k, stiffness, rtol=1e-6)
        # each semi-axis its eigenvalue times the scale; the smallest may sit at the floor
        # that keeps a flat ellipsoid in sight, the two others lie above it
        assert np.sum(values * scale > video.MIN_RADIUS_M) >= 2
        np.testing.assert_allclose(
            geom.size,
            np.maximum(values * scale, video.MIN_RADIUS_M),
            rtol=GEOM_FLOAT32_RTOL,
        )
        mat = np.asarray(geom.mat).reshape(
            3, 3
        )  # columns: the geom's axes in the world
        # each column along its eigenvector (up to sign), a right-handed frame
        np.testing.assert_allclose(
            np.abs(mat.T @ vectors), np.eye(3), atol=GEOM_FLOAT32_RTOL
        )
        assert np.linalg.det(mat) == pytest.approx(1.0, abs=GEOM_FLOAT32_RTOL)
        np.testing.assert_allclose(
            geom.pos, data.site_xpos[site], rtol=GEOM_FLOAT32_RTOL
        )
    # the stated scale is a round number of N/m per 10 cm, the stiffest axis near 15 cm
    per_legend = video.SCALE_LENGTH_M / scale
    assert per_legend == video.nice_step(per_legend)
    assert (
        0.3 * video.ELLIPSOID_REACH_M < values.max() * scale <= video.ELLIPSOID_REACH_M
    )


def test_a_joints_colour_follows_its_stiffness(model):
    """Two states: E1 at K_min, then at K_max; its link's colour changes, the others' stay."""
    k = np.full((2, 7), 2.0)
    k[1, 3] = 200.0  # E1
    state = video.Clip(
        model=model,
        times=np.array([0.0, 0.05]),
        q=np.stack([POSTURE, POSTURE]),
        x_r=np.stack([POSTURE, POSTURE]),
        k=k,
        duration=0.1,
        k_range=(2.0, 200.0),
    )
    from matplotlib import colormaps

    cmap = colormaps[video.COLORMAP]
    seen = []
    with video.Frames(state, 64, 48) as frames:
        for i in range(2):
            links = frames.scene_at(i)["links"]
            geoms = frames.renderer.scene.geoms
            seen.append({g: np.array(geoms[g].rgba) for g in links})
            assert sorted(set(links.values())) == list(range(7))  # every joint's link
    e1 = [g for g, j in links.items() if j == 3]
    others = [g for g, j in links.items() if j != 3]
    for g in e1:
        np.testing.assert_allclose(seen[0][g], cmap(0.0), rtol=GEOM_FLOAT32_RTOL)
        np.testing.assert_allclose(seen[1][g], cmap(1.0), rtol=GEOM_FLOAT32_RTOL)
        assert not np.allclose(seen[0][g], seen[1][g])
    for g in others:
        np.testing.assert_array_equal(seen[0][g], seen[1][g])
    # in between, on the logarithmic scale: sqrt(K_min K_max) is the middle colour
    np.testing.assert_allclose(
        video.joint_colours(np.array([20.0]), (2.0, 200.0))[0], cmap(0.5)
    )


def test_the_ghost_and_the_force_arrow(run):
    with video.Frames(run, 64, 48) as frames:
        first = frames.scene_at(0)  # the force is zero at t = 0
        last = frames.scene_at(len(run.times) - 1)
        geoms = frames.renderer.scene.geoms
        assert first["arrow"] is None
        arrow = geoms[last["arrow"]]
        assert arrow.type == mujoco.mjtGeom.mjGEOM_ARROW
        assert len(last["ghost"]) >= 7  # every link of the reference pose
        assert all(geoms[g].rgba[3] < 1 for g in last["ghost"])  # translucent


def _without_egl(monkeypatch):
    """MUJOCO_GL=egl where the EGL libraries are missing: MuJoCo's EGL module fails to import
    (as it does without libEGL), whatever this machine has."""
    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setitem(sys.modules, "mujoco.egl", None)


@pytest.mark.parametrize(
    "gl, message",
    [("egl", "MUJOCO_GL=egl"), ("nonsense", "MUJOCO_GL: 'nonsense'")],
)
def test_no_gl_context_is_refused_and_nothing_written(
    run, tmp_path, monkeypatch, gl, message
):
    if gl == "egl":
        _without_egl(monkeypatch)
    else:
        monkeypatch.setenv("MUJOCO_GL", gl)
    with pytest.raises(BioimpError, match=message) as err:
        video.write(run, tmp_path, video.VideoOptions(width=32, height=24))
    assert "apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri" in str(err.value)
    assert os.listdir(tmp_path) == []


def test_a_missing_encoder_names_the_extra_and_writes_nothing(
    run, tmp_path, monkeypatch
):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import fails
    with pytest.raises(BioimpError, match=r"pip install 'bioimp\[video\]'"):
        video.write(run, tmp_path, video.VideoOptions(width=32, height=24))
    assert os.listdir(tmp_path) == []


def test_the_cli_refuses_without_gl_before_the_run(tmp_path, monkeypatch, capsys):
    _without_egl(monkeypatch)
    out = tmp_path / "rep"
    argv = ["reproduce", "pouring", "--out", str(out), "--video", "--size", "32x24"]
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "MUJOCO_GL=egl" in lines[0] and "libegl1" in lines[0]
    assert "task pouring" not in captured.out  # refused before the closed loop
    assert not out.exists()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(fps=0.0), "fps: must be a positive number"),
        (dict(speed=float("inf")), "speed: must be a positive number"),
        (dict(width=63), "size: width must be an even number"),
        (dict(height=10_000), "size: height must be an even number"),
        (dict(strip_frames=0), "strip_frames: must be a positive integer"),
    ],
)
def test_bad_options_are_named(kwargs, message):
    with pytest.raises(BioimpError, match=message):
        video.VideoOptions(**kwargs)


@pytest.mark.parametrize("text", ["640", "640x", "axb", "640x480x2"])
def test_a_bad_size_is_refused(text):
    with pytest.raises(BioimpError, match="size: .* is not WIDTHxHEIGHT"):
        video.parse_size(text)


def test_an_unknown_config_id_lists_the_ids_there():
    table = pa.table({"config_id": [0, 1, 2, 3], "score": [3.0, 1.0, np.inf, 2.0]})
    assert video.sweep_config_id(table, "best") == 1
    assert video.sweep_config_id(table, "2") == 2
    for bad in ("7", "-1", "x"):
        with pytest.raises(BioimpError, match="config ids 0 to 3"):
            video.sweep_config_id(table, bad)
    gaps = pa.table({"config_id": [0, 5, 9], "score": [np.inf] * 3})
    with pytest.raises(BioimpError, match="config ids 0, 5, 9"):
        video.sweep_config_id(gaps, "4")
    with pytest.raises(BioimpError, match="every configuration failed"):
        video.sweep_config_id(gaps, "best")


def test_plot_video_of_a_sweep_configuration(tmp_path, capsys):
    """A 4-configuration sweep of 50 ms; the best one simulated again, as the sweep stored it."""
    spec = tmp_path / "g.toml"
    spec.write_text(
        "name = 'g'\ntask = 'sawing'\nduration = 0.05\n[axes]\npi = { values = [1.0, 1.3] }\n"
        "'task.force_scale' = { values = [0.5, 2.0] }\n[score]\neffort = 0.01\n"
    )
    out = tmp_path / "out"
    argv = ["sweep", str(spec), "--out", str(out), "--backend", "mujoco"]
    assert cli.main(argv + ["--no-progress", "--no-plots"]) == 0
    table = bioimp.sweep.results.load(out)
    video_args = ["--size", "32x24", "--fps", "40"]
    assert cli.main(["plot", str(out), "--video", "9", *video_args]) == 2
    assert "config ids 0 to 3" in capsys.readouterr().err
    assert not (out / "plots").exists()  # refused: nothing written
    assert cli.main(["plot", str(out), "--video", "best", *video_args]) == 0
    best = video.sweep_config_id(table, "best")
    printed = capsys.readouterr().out
    assert f"plots/video-{best}.mp4" in printed
    assert video.read_back(out / "plots" / f"video-{best}.mp4")["frames"] == 2
    assert (out / "plots" / f"frames-{best}.png").is_file()
    clip, info = video.sweep_clip(out, best)
    row = table.filter(pa.compute.equal(table["config_id"], best)).to_pylist()[0]
    # the same C program, run for one configuration instead of four
    assert info["simulated"]["rmse"] == pytest.approx(row["rmse"], rel=1e-9)
    assert clip.wrench is not None and np.abs(clip.wrench).max() > 0


def test_plot_video_of_a_fits_before_and_after(tmp_path, capsys):
    """A fit directory as `bioimp fit` leaves it (its spec copy and fit.json), with the
    fitted K_min of S0 well away from the start: the two videos show two different runs."""
    import json

    spec_path = tmp_path / "out" / "spec.toml"
    spec_path.parent.mkdir()
    spec_path.write_text(
        "name = 'f'\ntask = 'pouring'\nduration = 0.05\nstarts = 1\niterations = 1\n"
        "[parameters]\n'k_min.S0' = { bounds = [1.0, 100.0] }\n[loss]\ntracking = 1.0\n"
    )
    spec = bioimp.fit.spec.load(spec_path)
    meta = {
        "spec_hash": spec.hash(),
        "initial_values": {"k_min.S0": 2.0},
        "fitted_values": {"k_min.S0": 50.0},
    }
    (spec_path.parent / "fit.json").write_text(json.dumps(meta))
    out = spec_path.parent
    clips = {w: video.fit_clip(out, w) for w in ("before", "after")}
    # S0's stiffness never falls below its K_min: 2 before the fit, 50 after it
    assert clips["before"].k[:, 0].min() == 2.0 and clips["after"].k[:, 0].min() == 50.0
    assert "initial gains" in clips["before"].title
    args = ["plot", str(out), "--video", "after", "--size", "32x24", "--fps", "40"]
    assert cli.main(args) == 0
    assert video.read_back(out / "after.mp4")["frames"] == 2
    assert (out / "after-frames.png").is_file()
    assert cli.main(["plot", str(out), "--video", "3", "--size", "32x24"]) == 2
    assert "before or after" in capsys.readouterr().err


def test_reproduce_video_writes_beside_the_figure_and_an_overwrite_without_it_removes_it(
    tmp_path,
):
    task = tmp_path / "hold.toml"  # 0.25 s holding a posture with 1 kg at the hand
    task.write_text(
        "duration = 0.25\n[reference]\nposture = [0.0, -0.55, 0.0, 0.75, 0.0, 1.26, 0.0]\n"
        '[payload]\nmass = 1.0\n[gains]\nbase = "sawing"\n'
    )
    out = tmp_path / "rep"
    args = ["reproduce", str(task), "--out", str(out), "--backend", "mujoco"]
    assert cli.main(args + ["--video", "--size", "32x24", "--fps", "20"]) == 0
    assert sorted(os.listdir(out)) == sorted(
        bioimp.reproduce.OUTPUT_FILES + bioimp.reproduce.VIDEO_FILES
    )
    assert video.read_back(out / "video.mp4")["frames"] == 5  # 0.25 s at 20 fps
    assert (
        cli.main(args + ["--overwrite"]) == 0
    )  # no --video: the old video showed that run
    assert sorted(os.listdir(out)) == sorted(bioimp.reproduce.OUTPUT_FILES)
