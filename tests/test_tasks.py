"""Built-in tasks (Sec. 4), task files, and the paper's qualitative findings on simulated runs."""

import json

import numpy as np
import pytest

from bioimp import adaptation, reproduce, robots, tasks
from bioimp.errors import BioimpError
from bioimp.tasks._signals import read_table, resample

from .conftest import fresh_python

JOINTS = ("S0", "S1", "E0", "E1", "W0", "W1", "W2")


def test_registry_has_the_three_experiments():
    assert tasks.names() == ("pouring", "handover", "sawing")
    with pytest.raises(BioimpError, match="neither a built-in task"):
        tasks.get("juggling")


@pytest.mark.parametrize(
    "name, section", [("pouring", "4.1"), ("handover", "4.2"), ("sawing", "4.3")]
)
def test_builtin_tasks_carry_the_published_settings(name, section):
    task = tasks.get(name)
    assert task.source == f"Sec. {section}"
    assert task.control_rate == 2000.0  # Sec. 4
    assert task.gains == adaptation.PAPER_GAINS[name]
    model = task.model()
    assert model.opt.timestep == pytest.approx(0.0005)
    if task.demonstration is not None:
        assert (task.dmp.k, task.dmp.alpha_s, task.dmp.tau) == (100.0, 1.0, 1.0)
        demo = task.demonstration
        assert demo.shape[1] == 7 and np.all(np.isfinite(demo))
        lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
        assert np.all((demo > lo) & (demo < hi))
        # smooth and at rest at the start, as a human demonstration is
        vel = np.gradient(demo, task.dt, axis=0)
        assert np.abs(vel[0]).max() < 0.02 and np.abs(vel).max() < 2.0


def test_pouring_demonstration_keeps_w2_still_during_the_reach():
    task = tasks.get("pouring")
    t = np.arange(len(task.demonstration)) * task.dt
    w2 = task.demonstration[:, 6]
    assert np.ptp(w2[t <= 2.5]) < 1e-3
    assert np.ptp(w2[t > 2.5]) > 1.0  # the pouring rotation
    assert np.all(np.ptp(task.demonstration[t <= 2.5, :6], axis=0) > 0.05)


def test_payload_weight_is_released_at_the_handover():
    task = tasks.get("handover")
    w = task.wrench()
    t = task.times
    assert w[t < 2.5, 2] == pytest.approx(-0.5 * 9.81)
    assert np.all(w[t > 2.61, :] == 0.0)
    heavier = task.wrench(payload_mass=2.0)
    assert heavier[0, 2] == pytest.approx(-2.0 * 9.81)


def test_saw_force_pushes_and_pulls_along_the_saw_with_varying_strength():
    task = tasks.get("sawing")
    f = task.wrench()[:, :3]
    direction = np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0])
    along = f @ direction
    np.testing.assert_allclose(f, along[:, None] * direction, atol=1e-12)
    peaks = [
        np.abs(along[(task.times >= 2 * k) & (task.times < 2 * k + 2)]).max()
        for k in range(5)
    ]
    np.testing.assert_allclose(peaks, [8, 13, 10, 16, 12], rtol=1e-3)
    assert task.wrench(force_scale=2.0)[:, :3] == pytest.approx(2 * f)


def test_the_saw_force_loads_only_the_pitch_joints(baxter):
    """With S0 = E0 = W0 = W2 = 0 the saw's stroke plane holds S1, E1 and W1 only (Sec. 4.3)."""
    import mujoco

    task = tasks.get("sawing")
    data = mujoco.MjData(baxter)
    data.qpos[:] = task.posture
    mujoco.mj_forward(baxter, data)
    site = robots.end_effector_site(baxter)
    jp, jr = np.zeros((3, 7)), np.zeros((3, 7))
    mujoco.mj_jacSite(baxter, data, jp, jr, site)
    wrench = task.wrench()[np.abs(task.wrench()[:, 0]).argmax()]
    tau = jp.T @ wrench[:3] + jr.T @ wrench[3:]
    assert np.all(np.abs(tau[[1, 3, 5]]) > 1.0)
    assert np.all(np.abs(tau[[0, 2, 4, 6]]) < 1e-3)  # vs > 1 N m on the pitch joints


def test_resample_cubic_is_accurate_and_keeps_the_time_span():
    t = np.arange(101) / 100.0
    x = np.stack([np.sin(2 * np.pi * t), np.cos(np.pi * t)], axis=1)
    y = resample(x, 100.0, 2000.0, smooth=True)
    assert len(y) == 2001
    tt = np.arange(2001) / 2000.0
    expected = np.stack([np.sin(2 * np.pi * tt), np.cos(np.pi * tt)], axis=1)
    np.testing.assert_allclose(y, expected, atol=2e-5)


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6, 501])
def test_the_smooth_resample_is_scipys_not_a_knot_spline(n):
    """`resample(smooth=True)` against ``scipy.interpolate.CubicSpline`` (not-a-knot), the
    spline it writes out, on random samples of every length it treats apart and on the
    pouring demonstration: equal to rounding."""
    from scipy.interpolate import CubicSpline

    from bioimp.tasks._builtin import DEMO_RATE_HZ, _demo_path

    rng = np.random.default_rng(n)
    samples = [rng.normal(size=(n, 3))]
    if n == 501:
        samples.append(read_table(_demo_path("pouring"), "demo", (7,))[0])
    for x in samples:
        t = np.arange(len(x)) / DEMO_RATE_HZ
        y = resample(x, DEMO_RATE_HZ, 2000.0, smooth=True)
        want = CubicSpline(t, x, axis=0)(np.arange(len(y)) / 2000.0)
        np.testing.assert_allclose(y, want, rtol=0, atol=1e-12 * np.abs(want).max())


def test_a_one_sample_demonstration_is_refused_by_name():
    with pytest.raises(BioimpError, match="at least 2 samples to resample, got 1"):
        resample(np.zeros((1, 7)), 100.0, 2000.0, smooth=True)


def test_loading_a_task_leaves_scipy_interpolate_unimported():
    """A fit or a simulation of a built-in task does not pay for ``scipy.interpolate``."""
    code = (
        "import sys\n"
        "from bioimp import tasks\n"
        "task = tasks.get('pouring')\n"
        "task.reference()\n"
        "print('scipy.interpolate' in sys.modules)\n"
    )
    assert fresh_python(code).strip() == "False"


# --- task files -------------------------------------------------------------------------------


def _demo_csv(path, demo, header=True):
    np.savetxt(
        path,
        demo,
        delimiter=",",
        header=",".join(JOINTS) if header else "",
        comments="",
    )


def _write_task(tmp_path, body: str):
    path = tmp_path / "task.toml"
    path.write_text(body)
    return path


@pytest.fixture
def demo_100hz():
    from bioimp import demos

    start = np.array([0.0, -0.55, 0.0, 0.75, 0.0, 1.26, 0.0])
    return demos.minimum_jerk(start, start + 0.3, 2.0, 0.01)


def test_task_file_with_a_csv_demonstration(tmp_path, demo_100hz):
    _demo_csv(tmp_path / "demo.csv", demo_100hz)
    path = _write_task(
        tmp_path,
        """
name = "lift"
robot = "baxter_left"
[demonstration]
file = "demo.csv"
rate = 100
[payload]
mass = 0.3
[gains]
base = "handover"
pi = 1.1
""",
    )
    task = tasks.get(str(path))
    assert task.name == "lift" and task.n_steps == 4000 and task.duration == 2.0
    assert task.demonstration.shape == (4001, 7)
    np.testing.assert_allclose(task.demonstration[::20], demo_100hz, atol=1e-9)
    assert task.gains["pi"] == 1.1 and task.gains["a"] == 0.8
    assert task.wrench()[0, 2] == pytest.approx(-0.3 * 9.81)


def test_task_file_with_npy_demo_and_force_file(tmp_path, demo_100hz):
    np.save(tmp_path / "demo.npy", demo_100hz)
    force = np.zeros((21, 3))
    force[:, 0] = np.linspace(0, 10, 21)
    np.savetxt(tmp_path / "force.csv", force, delimiter=",")
    path = _write_task(
        tmp_path,
        """
duration = 1.5
[demonstration]
file = "demo.npy"
rate = 100
[force]
file = "force.csv"
rate = 10
[gains]
base = "pouring"
""",
    )
    task = tasks.from_file(path)
    assert task.name == "task" and task.n_steps == 3000
    w = task.wrench()
    assert w.shape == (3000, 6)
    assert w[2000, 0] == pytest.approx(10.0 * 1.0 / 2.0)  # linear, 5 N at t = 1 s
    assert np.all(w[:, 3:] == 0)


def test_task_file_with_a_posture(tmp_path):
    path = _write_task(
        tmp_path,
        """
duration = 0.5
[reference]
posture = [0.0, -0.55, 0.0, 0.75, 0.0, 1.26, 0.0]
[gains]
base = "sawing"
""",
    )
    task = tasks.from_file(path)
    assert task.reference().shape == (7,) and task.n_steps == 1000


@pytest.mark.parametrize(
    "body, files, message",
    [
        (
            "[demonstration]\nfile = 'missing.csv'\nrate = 100",
            {},
            "demonstration.file: no such file",
        ),
        (
            "[demonstration]\nfile = 'demo.csv'\nrate = 100",
            {"cols": 6},
            r"line 2 has 6 cells, expected 7 \(as the header\)",
        ),
        (
            "[demonstration]\nfile = 'demo.csv'\nrate = 100",
            {"names": True},
            "do not match the robot's joints",
        ),
        (
            "[demonstration]\nfile = 'demo.csv'\nrate = 100",
            {"out": True},
            "joint E1 is .* outside its range",
        ),
        (
            "[demonstration]\nfile = 'demo.csv'\nrate = 100",
            {"nan": True},
            "non-finite value at row 5",
        ),
        (
            "[demonstration]\nfile = 'demo.csv'\nrate = -1",
            {},
            "demonstration.rate: must be a finite number > 0",
        ),
        (
            "control_rate = 0\n[demonstration]\nfile = 'demo.csv'\nrate = 100",
            {},
            "task.control_rate: must be a finite number > 0, got 0",
        ),
        (
            "duration = nan\n[reference]\nposture = [0,0,0,0,0,0,0]",
            {},
            "task.duration: must be a finite number > 0, got nan",
        ),
        (
            "duration = 1e-5\n[reference]\nposture = [0,0,0,0,0,0,0]",
            {},
            "task.duration: 1e-05 s is shorter than one control step",
        ),
        (
            "duration = 1e9\n[reference]\nposture = [0,0,0,0,0,0,0]",
            {},
            "task.duration: 1e.09 s at 2000 Hz is 2,000,000,000,000 control steps, more than",
        ),
        (
            "duration = 1\n[reference]\nposture = ['a',0,0,0,0,0,0]",
            {},
            "reference.posture: must be a list of 7 angles",
        ),
        ("[demonstration]\nfile = 'demo.csv'", {}, "demonstration.rate: required"),
        ("duration = 1\n", {}, "exactly one of"),
        (
            "colour = 'red'\n[reference]\nposture = [0,0,0,0,0,0,0]",
            {},
            "unknown key.*colour",
        ),
        (
            "duration = 1\n[reference]\nposture = [0, 0]",
            {},
            "reference.posture: needs 7",
        ),
        (
            "[demonstration]\nfile = 'demo.csv'\nrate = 100\n[dmp]\nn_basis = 'many'",
            {},
            "dmp.n_basis: must be an integer >= 2, got 'many'",
        ),
        (
            "[demonstration]\nfile = 'demo.csv'\nrate = 100\n[dmp]\nk = 'stiff'",
            {},
            "dmp.k: must be a positive number, got 'stiff'",
        ),
        (
            "duration = 1\n[reference]\nposture = [0,0,0,0,0,0,0]\n[gains]\nbase = 'juggle'",
            {},
            "gains.base",
        ),
        (
            "duration = 1\n[reference]\nposture = [0,0,0,0,0,0,0]\n[gains]\nbase = 'pouring'\nbeta = [1, 2]",
            {},
            "beta",
        ),
        (
            "duration = 1\n[reference]\nposture = [0,0,0,0,0,0,0]\n[gains]\npi = 1",
            {},
            "gains: missing delta, alpha",
        ),
        (
            "robot = 'nope.xml'\nduration = 1\n[reference]\nposture = [0,0,0,0,0,0,0]",
            {},
            "robot",
        ),
        (
            "duration = 1\n[reference]\nposture = [0,0,0,0,0,0,0]\n[force]\nfile = 'f.csv'\nrate = 100",
            {"force": True},
            "shorter than the task's duration",
        ),
    ],
)
def test_task_file_errors_name_the_field(tmp_path, demo_100hz, body, files, message):
    demo = demo_100hz[:201].copy()
    if files.get("cols"):
        demo = demo[:, : files["cols"]]
    if files.get("out"):
        demo[50, 3] = 3.0
    if files.get("nan"):
        demo[5, 2] = np.nan
    names = files.get("names")
    if names:
        np.savetxt(
            tmp_path / "demo.csv",
            demo,
            delimiter=",",
            header="a,b,c,d,e,f,g",
            comments="",
        )
    else:
        _demo_csv(tmp_path / "demo.csv", demo)
    if files.get("force"):
        np.savetxt(tmp_path / "f.csv", np.zeros((10, 3)), delimiter=",")
    path = _write_task(tmp_path, body)
    with pytest.raises(BioimpError, match=message):
        tasks.from_file(path)


# --- the paper's findings on the simulated Baxter (C backend, float64) -------------------------


@pytest.fixture(scope="module")
def runs():
    return {
        name: reproduce.run(tasks.get(name), backend="mujoco") for name in tasks.names()
    }


def _k(rep):
    return np.asarray(rep.result.traces["k"])


def test_all_three_tasks_run_stably(runs):
    for rep in runs.values():
        assert not bool(rep.result.metrics["diverged"])
        assert not bool(rep.result.metrics["out_of_range"])


def test_pouring_stiffness_rises_from_kmin_then_falls_back(runs):
    """Sec. 4.1: "almost all the stiffness profiles ... increasing from a small value and then
    decreasing". On the simulated Baxter 5 of 7 joints do; W0 and W1 stay at K_min (README)."""
    k = _k(runs["pouring"])
    k_min = 2.0
    rose = k.max(axis=0) > k_min + 1.0
    fell = k[-1] < k.max(axis=0) - 0.5 * (k.max(axis=0) - k_min)
    assert np.all(k[0] == k_min)
    assert np.sum(rose & fell) >= 5, (k.max(axis=0), k[-1])


def test_pouring_w2_adapts_only_once_the_pouring_starts(runs):
    """Sec. 4.1: W2's stiffness and feedforward "keep constant during the reaching phase and
    thereafter they adapt ... (starting from about 2.5 s)"."""
    rep = runs["pouring"]
    t, k, u = rep.times, _k(rep)[:, 6], np.asarray(rep.result.traces["u"])[:, 6]
    before, after = t < 2.4, t > 2.5
    assert np.ptp(k[before]) < 0.01 and np.abs(u[before]).max() < 0.01
    assert np.ptp(k[after]) > 5.0 and np.abs(u[after]).max() > 0.2


def test_handover_joints_that_barely_move_stay_at_kmin(runs):
    """Sec. 4.2: "If one joint is not particularly involved, its impedance keeps at the smallest
    value"; the joints that move adapt."""
    rep = runs["handover"]
    k = _k(rep)
    moves = np.ptp(rep.task.demonstration, axis=0)
    still, moving = moves < 0.05, moves > 0.2
    assert still.sum() >= 3 and moving.sum() >= 3
    np.testing.assert_allclose(k[:, still], 15.0, atol=1e-6)
    assert np.all(k[:, moving].max(axis=0) > 20.0)


def test_sawing_stiffness_follows_the_strokes_on_s1_e1_w1(runs):
    """Sec. 4.3: S1, E1 and W1 adapt their stiffness to the partner's strokes; S0, E0, W0, W2 stay
    nearly constant."""
    rep = runs["sawing"]
    k, t = _k(rep), rep.times
    for j in (1, 3, 5):  # S1, E1, W1
        per_stroke = [k[(t >= 2 * s) & (t < 2 * s + 2), j] for s in range(5)]
        peaks = np.array([p.max() for p in per_stroke])
        assert np.sum(peaks > 5.0 + 10.0) >= 3, (j, peaks)
        assert all(p.min() < 5.0 + 1.0 for p in per_stroke)  # falls back between pulls
    # stronger strokes, stiffer E1 (strokes 8, 13, 10, 16, 12 N)
    e1 = [k[(t >= 2 * s) & (t < 2 * s + 2), 3].max() for s in range(5)]
    assert np.argsort(e1).tolist() == [0, 2, 4, 1, 3]
    np.testing.assert_allclose(k[:, [0, 2, 4, 6]], 5.0, atol=0.5)


# --- reproduce outputs ------------------------------------------------------------------------


def test_reproduce_writes_figure_profile_and_metrics(tmp_path, runs):
    paths = reproduce.write(runs["handover"], tmp_path / "out")
    assert [p.split("/")[-1] for p in paths] == [
        "figure.png",
        "profile.csv",
        "metrics.json",
    ]
    png = (tmp_path / "out" / "figure.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    header = (tmp_path / "out" / "profile.csv").read_text().splitlines()[0].split(",")
    assert header[:2] == ["t", "q_S0"] and "K_W2" in header and "F_fz" in header
    table = np.loadtxt(tmp_path / "out" / "profile.csv", delimiter=",", skiprows=1)
    assert table.shape == (len(runs["handover"].times), len(header))
    meta = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert meta["backend"] == "mujoco" and meta["task"]["source"] == "Sec. 4.2"
    assert meta["environment"]["versions"]["mujoco"] == "4.0.1"
    assert meta["metrics"]["diverged"] is False
    assert not [p for p in (tmp_path / "out").iterdir() if p.name.startswith(".")]


def test_trace_every_keeps_traces_short_and_divides_n_steps():
    assert reproduce.trace_every(20000) == 4
    assert reproduce.trace_every(10000) == 2
    assert reproduce.trace_every(4001 - 1) == 1
    assert (
        reproduce.trace_every(5003) == 5003
    )  # a prime: one row rather than a wrong length


def test_a_ragged_csv_names_its_line(tmp_path):
    from bioimp.tasks._signals import read_table

    path = tmp_path / "ragged.csv"
    path.write_text("1,2,3\n4,5,6\n7,8\n")
    with pytest.raises(
        BioimpError, match=r"line 3 has 2 cells, expected 3 \(as the first row\)"
    ):
        read_table(path, "force.file", (3, 6))
    path.write_text("1,2,3\n4,x,6\n")
    with pytest.raises(BioimpError, match="line 2 has a non-numeric cell 'x'"):
        read_table(path, "force.file", (3, 6))


def test_the_task_api_names_its_bad_arguments():
    """`tasks.get` with something that is not a name or a path, and `Task.wrench` with a
    negative payload (an upward weight) or a non-finite force scale, are named errors."""
    with pytest.raises(BioimpError, match="task: a built-in task's name .* got None"):
        tasks.get(None)
    task = tasks.get("handover")
    with pytest.raises(
        BioimpError, match="payload_mass: must be a finite number >= 0 kg"
    ):
        task.wrench(payload_mass=-1.0)
    with pytest.raises(
        BioimpError, match="force_scale: must be a finite number, got nan"
    ):
        task.wrench(force_scale=float("nan"))
    np.testing.assert_allclose(task.wrench(payload_mass=0.0), 0.0)
