"""Videos of a run: the arm as it moves, with its adapted stiffness drawn on it (paper Eqs. 12, 22).

Each frame shows, from one fixed camera:

- the simulated arm at the measured angles q, each link coloured by the stiffness K(t) of the
  joint that moves it (Eq. 22's adapted K), on one colour scale for the whole video, from the
  gains' K_min to their K_max (logarithmic where K_min > 0), drawn as a bar at the bottom;
- a translucent ghost of the reference pose x_r (the DMP's output, Eqs. 1-6, or the posture);
- the end-point translational stiffness ellipsoid: the joint stiffness of Eq. 12,
  K = diag(K_1 .. K_n) in N m/rad, seen at the end-effector site through the site's translational
  Jacobian J (3 x n, m/rad). For a square J that is J^-T K J^-1; the 7-joint arm is redundant,
  its J has no inverse, and the stiffness felt at the end point (the force for a small
  displacement with the joints free to move in the null space) is (J K^-1 J^T)^-1 in N/m, which
  equals J^-T K J^-1 where J is square. Its semi-axes lie along the eigenvectors, each as long as
  its eigenvalue (Burdet and Franklin's stiffness ellipse: the restoring force of a unit
  displacement) times one scale for the whole video, stated on the frame;
- the external force at the end effector (Eq. 7) as an arrow while it acts, on a stated scale;
- the time, the playback speed and the DMP's phase s = exp(-alpha_s t / tau) (Eq. 3) in the top
  left corner.

Rendering is MuJoCo's own OpenGL renderer, headless: the context is the one ``MUJOCO_GL`` names
(``egl`` when it is unset; ``osmesa``; ``glfw``/``glx`` on a display). With no context to be had,
`check_available` and `write` refuse with one error naming ``MUJOCO_GL`` and what to install, and
nothing is written. Encoding to H.264 MP4 goes through imageio-ffmpeg, which ships its own ffmpeg
binary: the optional extra ``pip install 'bioimp[video]'``.

Where a run comes from: `from_reproduction` (a task's `bioimp.reproduce.run`), `sweep_clip` (one
configuration of a finished sweep, simulated again on the C backend from its stored values) and
`fit_clip` (a fit's initial or fitted gains, as its before.png / after.png draw them).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import os
import re
import tempfile
import warnings

import mujoco
import numpy as np

from bioimp import provenance, robots
from bioimp.errors import BioimpError

INSTALL = "pip install 'bioimp[video]'"
VIDEO_FILE = "video.mp4"
STRIP_FILE = "frames.png"
GL_BACKENDS = ("egl", "osmesa", "glfw", "glx")
# what a Debian/Ubuntu machine needs for each (EGL: the vendor-neutral loader and Mesa's driver)
GL_PACKAGES = {
    "egl": "libegl1 libegl-mesa0 libgl1-mesa-dri",
    "osmesa": "libosmesa6",
    "glfw": "libglfw3",
    "glx": "libgl1 libglx-mesa0",
}
DEFAULT_FPS = 30.0
DEFAULT_SIZE = (640, 480)
DEFAULT_STRIP_FRAMES = 6
MAX_FRAMES = 100_000  # one video; a longer one is a job for several
MAX_SIZE = 4096  # pixels a side
# no multisampling (MuJoCo's default is 4): a third of a software-rendered frame's time, and
# the frames look alike at these sizes
OFFSCREEN_SAMPLES = 0

GHOST_RGBA = (0.45, 0.7, 1.0, 0.28)
GHOST_INFLATE = 1.04
ELLIPSOID_RGBA = (0.15, 0.9, 0.35, 0.6)
ARROW_RGBA = (1.0, 0.45, 0.0, 1.0)
# links past the last joint (the hand): translucent, the ellipsoid at the site inside it shows
HAND_RGBA = (0.6, 0.6, 0.6, 0.35)
AZIMUTH_DEG = 210.0  # the camera: from the front and the left arm's side
ELEVATION_DEG = -15.0  # slightly from above
COLORMAP = "plasma"  # compliant dark purple to stiff yellow
# the run's largest stiffness eigenvalue and force are drawn this long (m): readable beside a
# 1 m arm; the scales are then rounded to 1-2-5 steps and stated on the frame
ELLIPSOID_REACH_M = 0.15
ARROW_REACH_M = 0.25
ARROW_WIDTH_M = 0.012
# a semi-axis is drawn at least this long, so that a flat ellipsoid stays in sight
MIN_RADIUS_M = 0.006
FORCE_SHOWN_N = 1e-3  # |F| above which the arrow is drawn (a force "acts")
SCALE_LENGTH_M = 0.1  # the length the frame's scale legend speaks of (10 cm)
K_FLOOR = 1e-9  # N m/rad: a joint at K = 0 (K_min may be 0) taken as this, not infinitely soft


# --- what a video shows --------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class VideoOptions:
    """How a run is turned into a video.

    Attributes:
      fps: frames per second of the video.
      speed: simulated seconds per video second (1: real time; 0.5: twice as slow).
      width, height: pixels, each even (H.264's 4:2:0 colour) and at most `MAX_SIZE`.
      strip_frames: frames, evenly spaced from the first to the last, in the still strip.
      max_frames: None, or render at most this many frames (a preview of the start).
    """

    fps: float = DEFAULT_FPS
    speed: float = 1.0
    width: int = DEFAULT_SIZE[0]
    height: int = DEFAULT_SIZE[1]
    strip_frames: int = DEFAULT_STRIP_FRAMES
    max_frames: int | None = None

    def __post_init__(self):
        for name in ("fps", "speed"):
            value = getattr(self, name)
            if not (_is_number(value) and math.isfinite(value) and value > 0):
                raise BioimpError(f"{name}: must be a positive number, got {value!r}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if not (_is_int(value) and 2 <= value <= MAX_SIZE and value % 2 == 0):
                raise BioimpError(
                    f"size: {name} must be an even number of pixels in [2, {MAX_SIZE}], "
                    f"got {value!r}"
                )
        if not (_is_int(self.strip_frames) and self.strip_frames >= 1):
            raise BioimpError(
                f"strip_frames: must be a positive integer, got {self.strip_frames!r}"
            )
        if self.max_frames is not None and not (
            _is_int(self.max_frames) and self.max_frames >= 1
        ):
            raise BioimpError(
                f"max_frames: must be None or a positive integer, got {self.max_frames!r}"
            )

    def n_frames(self, duration: float) -> int:
        """Frames of a video of ``duration`` simulated seconds: duration / speed * fps."""
        n = max(1, round(duration / self.speed * self.fps))
        if n > MAX_FRAMES:
            raise BioimpError(
                f"fps, speed: {duration:g} s at speed {self.speed:g} and {self.fps:g} fps "
                f"make {n:,} frames, more than {MAX_FRAMES:,}; lower --fps or raise --speed"
            )
        return n if self.max_frames is None else min(n, self.max_frames)

    def frame_times(self, duration: float) -> np.ndarray:
        """(F,) simulated instants (s) of the frames: i * speed / fps."""
        return np.arange(self.n_frames(duration)) * self.speed / self.fps


def parse_size(text: str) -> tuple[int, int]:
    """``"640x480"`` -> (640, 480).

    Raises:
      BioimpError: not WIDTHxHEIGHT in positive integers.
    """
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text or "")
    if not m:
        raise BioimpError(f"size: {text!r} is not WIDTHxHEIGHT, e.g. 640x480")
    return int(m.group(1)), int(m.group(2))


@dataclasses.dataclass(frozen=True, eq=False)
class Clip:
    """A run as a video shows it, sampled at the instants ``times``.

    Attributes:
      model: the robot (its kinematics place the links).
      times: (R,) s, increasing, the first at the run's start.
      q: (R, n) measured joint angles, rad.
      x_r: (R, n) reference angles, rad.
      k: (R, n) adapted stiffness K, N m/rad.
      duration: the run's length, s (the last sample holds until then).
      k_range: (K_min, K_max) of the colour scale, N m/rad.
      wrench: None, or (R, 6) world-frame external wrench at the end effector (N, N m).
      phase: None, or (R,) the DMP's phase s (Eq. 3).
      title: a line naming the run.
    """

    model: mujoco.MjModel
    times: np.ndarray
    q: np.ndarray
    x_r: np.ndarray
    k: np.ndarray
    duration: float
    k_range: tuple[float, float]
    wrench: np.ndarray | None = None
    phase: np.ndarray | None = None
    title: str = ""

    def __post_init__(self):
        n = self.model.nq
        t = np.asarray(self.times, float)
        if t.ndim != 1 or not len(t) or not np.all(np.isfinite(t)):
            raise BioimpError("times: must be a non-empty (R,) array of finite seconds")
        if len(t) > 1 and not np.all(np.diff(t) > 0):
            raise BioimpError("times: must increase")
        for name in ("q", "x_r", "k"):
            shape = np.shape(getattr(self, name))
            if shape != (len(t), n):
                raise BioimpError(
                    f"{name}: expected ({len(t)}, {n}) (samples, joints), got {shape}"
                )
        if self.wrench is not None and np.shape(self.wrench) != (len(t), 6):
            raise BioimpError(
                f"wrench: expected ({len(t)}, 6), got {np.shape(self.wrench)}"
            )
        if self.phase is not None and np.shape(self.phase) != (len(t),):
            raise BioimpError(
                f"phase: expected ({len(t)},), got {np.shape(self.phase)}"
            )
        lo, hi = self.k_range
        if not (0 <= lo < hi < np.inf):
            raise BioimpError(
                f"k_range: must be 0 <= K_min < K_max < inf, got {self.k_range!r}"
            )
        if not (math.isfinite(self.duration) and self.duration >= t[-1]):
            raise BioimpError(
                f"duration: must be finite and reach the last sample ({t[-1]:g} s), "
                f"got {self.duration!r}"
            )
        if robots.end_effector_site(self.model) is None:
            raise BioimpError("model: has no site to draw the end-point stiffness at")

    def index(self, t: float) -> int:
        """The sample shown at simulated time ``t``: the last one at or before it."""
        i = int(np.searchsorted(self.times, t + 1e-12, side="right")) - 1
        return min(max(i, 0), len(self.times) - 1)


def clip(
    model,
    traces: dict,
    times,
    *,
    k_range,
    duration: float | None = None,
    wrench=None,
    phase=None,
    title: str = "",
) -> Clip:
    """A `Clip` of one configuration's traces (`bioimp.simulate(..., trace_every=...)`).

    Args:
      model: the robot.
      traces: name -> (R, n) arrays of `bioimp.sim.TRACE_FIELDS` (q, x_r and k are used); a
        leading batch axis of size 1 is dropped.
      times: (R,) s, the traces' sample instants.
      k_range: (K_min, K_max) of the colour scale, N m/rad; e.g. the gains' smallest k_min and
        largest k_max.
      duration: the run's length, s (default: one sample interval past the last sample).
      wrench: None, or the external wrench, (R, 6) or (R, 3) (force only), at ``times``.
      phase: None, or (R,) the DMP's phase at ``times``.
      title: a line naming the run.
    """
    times = np.asarray(times, float)

    def one(name):
        a = np.asarray(traces[name], float)
        return a[0] if a.ndim == 3 and a.shape[0] == 1 else a

    if duration is None:
        step = times[1] - times[0] if len(times) > 1 else float(model.opt.timestep)
        duration = float(times[-1] + step)
    if wrench is not None:
        wrench = np.asarray(wrench, float)
        if wrench.ndim == 2 and wrench.shape[1] == 3:
            wrench = np.concatenate([wrench, np.zeros_like(wrench)], axis=1)
    return Clip(
        model=model,
        times=times,
        q=one("q"),
        x_r=one("x_r"),
        k=one("k"),
        duration=float(duration),
        k_range=(float(k_range[0]), float(k_range[1])),
        wrench=wrench,
        phase=None if phase is None else np.asarray(phase, float),
        title=title,
    )


def gains_k_range(gains) -> tuple[float, float]:
    """(smallest K_min, largest K_max) over the joints of `bioimp.adaptation.Gains`."""
    return float(np.min(gains.k_min)), float(np.max(gains.k_max))


def dmp_phase(task, times, tau: float | None = None) -> np.ndarray | None:
    """The DMP's phase s = exp(-alpha_s t / tau) (Eq. 3) at ``times``; None for a posture."""
    if task.demonstration is None:
        return None
    tau = task.dmp.tau if tau is None else float(tau)
    return np.exp(-task.dmp.alpha_s * np.asarray(times, float) / tau)


def from_reproduction(rep, title: str | None = None) -> Clip:
    """The `Clip` of a `bioimp.reproduce.Reproduction` (a task run with its traces)."""
    task = rep.task
    gains = task.make_gains(rep.result.traces["k"].shape[-1])
    return clip(
        task.model(),
        rep.result.traces,
        rep.times,
        k_range=gains_k_range(gains),
        duration=task.duration,
        wrench=rep.wrench,
        phase=dmp_phase(task, rep.times),
        title=title if title is not None else f"{task.name} ({task.source})",
    )


# --- the stiffness drawn at the end point ----------------------------------------------------


def endpoint_stiffness(model, data, k, site: int | None = None) -> np.ndarray:
    """The translational stiffness at the end-effector site, (3, 3) N/m:
    (J K^-1 J^T)^-1 with J the site's translational Jacobian (3 x nv, m/rad) at ``data``'s
    kinematics and K = diag(k) (Eq. 12, N m/rad); J^-T K J^-1 where J is square (see the module
    docstring). A joint at K = 0 is taken as `K_FLOOR`."""
    site = robots.end_effector_site(model) if site is None else site
    jacp = np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jacp, None, site)
    compliance = (jacp / np.maximum(np.asarray(k, float), K_FLOOR)) @ jacp.T
    return np.linalg.pinv(compliance, hermitian=True)


def ellipsoid(stiffness: np.ndarray, scale: float):
    """Semi-axes (3,) m and axes (3, 3), columns the unit directions (a right-handed frame), of
    the stiffness ellipsoid: eigenvalue lambda_i (N/m) drawn ``scale`` * lambda_i long (m per
    N/m), at least `MIN_RADIUS_M`."""
    values, vectors = np.linalg.eigh(0.5 * (stiffness + stiffness.T))
    if np.linalg.det(vectors) < 0:
        vectors[:, 2] = -vectors[:, 2]
    return np.maximum(values * scale, MIN_RADIUS_M), vectors


def nice_step(value: float) -> float:
    """The smallest of 1, 2, 5 times a power of ten that is >= ``value`` (> 0)."""
    exp = math.floor(math.log10(value))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * 10.0**exp >= value * (1 - 1e-12):
            return m * 10.0**exp
    return 10.0 ** (exp + 1)


def joint_colours(k, k_range) -> np.ndarray:
    """(n, 4) RGBA of joints at stiffness ``k`` (N m/rad) on the `COLORMAP` from K_min to K_max:
    logarithmic where K_min > 0, else linear; values outside the range take its end colours."""
    from matplotlib import colormaps

    return colormaps[COLORMAP](_k_fraction(np.asarray(k, float), k_range))


def _k_fraction(k, k_range):
    lo, hi = k_range
    if lo > 0:
        f = np.log(np.maximum(k, lo) / lo) / np.log(hi / lo)
    else:
        f = (k - lo) / (hi - lo)
    return np.clip(f, 0.0, 1.0)


# --- rendering --------------------------------------------------------------------------------


def _gl_backend() -> str:
    name = os.environ.get("MUJOCO_GL", "").strip().lower() or "egl"
    if name not in GL_BACKENDS:
        raise BioimpError(
            f"MUJOCO_GL: {name!r} cannot render headless here; set MUJOCO_GL to one of "
            f"{', '.join(GL_BACKENDS)} (egl: headless, on Debian/Ubuntu apt-get install "
            f"{GL_PACKAGES['egl']}); nothing was written"
        )
    return name


def _gl_context(width: int, height: int):
    """An OpenGL context of the backend `_gl_backend` names, made current."""
    name = _gl_backend()
    try:
        if name == "egl":
            from mujoco.egl import GLContext
        elif name == "osmesa":
            from mujoco.osmesa import GLContext
        else:
            from mujoco.glfw import GLContext
        ctx = GLContext(width, height)
        ctx.make_current()
    except Exception as err:  # ImportError, OSError, PyOpenGL's and GLFW's own errors
        display = " and a display" if name in ("glfw", "glx") else ""
        raise BioimpError(
            f"rendering: no OpenGL context through MUJOCO_GL={name} "
            f"({type(err).__name__}: {str(err).strip()[:200]}); on Debian/Ubuntu it needs "
            f"apt-get install {GL_PACKAGES[name]}{display}; or set MUJOCO_GL to another of "
            f"{', '.join(GL_BACKENDS)} (egl: headless, {GL_PACKAGES['egl']}); nothing was "
            "written"
        ) from None
    return ctx


def _encoder():
    try:
        import imageio_ffmpeg
    except ImportError:
        raise BioimpError(
            f"video: the encoder (imageio-ffmpeg) is not installed: {INSTALL}; nothing was "
            "written"
        ) from None
    return imageio_ffmpeg


def check_available(options: VideoOptions | None = None) -> None:
    """Refuse now, before a run is simulated, where a video could not be written: no encoder
    (the ``video`` extra) or no OpenGL context (``MUJOCO_GL``).

    Raises:
      BioimpError: naming what is missing and how to install it.
    """
    options = options or VideoOptions()
    _encoder()
    with _Renderer(_tiny_model(), options.width, options.height):
        pass


def _tiny_model():
    return mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><geom size='0.1'/></worldbody></mujoco>"
    )


class _Renderer:
    """MuJoCo's scene and offscreen render of one model at one size (one GL context)."""

    def __init__(self, model, width: int, height: int, max_geom: int = 2000):
        self.model = copy.deepcopy(model)  # its offscreen buffer is sized to the video
        vis = self.model.vis.global_
        vis.offwidth = max(vis.offwidth, width)
        vis.offheight = max(vis.offheight, height)
        self.model.vis.quality.offsamples = OFFSCREEN_SAMPLES
        light = (
            self.model.vis.headlight
        )  # lit from the camera, whatever the MJCF's lights
        light.ambient[:], light.diffuse[:] = (0.35, 0.35, 0.35), (0.6, 0.6, 0.6)
        self.width, self.height = width, height
        self.ctx = _gl_context(width, height)
        try:
            self.con = mujoco.MjrContext(
                self.model, mujoco.mjtFontScale.mjFONTSCALE_100
            )
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.con)
        except Exception as err:
            self.ctx.free()
            raise BioimpError(
                f"rendering: MuJoCo could not set up its offscreen buffer ({err}); check "
                f"MUJOCO_GL and the OpenGL driver ({GL_PACKAGES['egl']} for egl)"
            ) from None
        self.scene = mujoco.MjvScene(self.model, maxgeom=max_geom)
        # software GL (llvmpipe) spends most of a frame on shadow maps and reflections, which a
        # diagram of the arm does not need
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.option = mujoco.MjvOption()
        self.perturb = mujoco.MjvPerturb()
        self.camera = mujoco.MjvCamera()
        mujoco.mjv_defaultFreeCamera(self.model, self.camera)
        self.rect = mujoco.MjrRect(0, 0, width, height)
        self.pixels = np.empty((height, width, 3), np.uint8)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        if getattr(self, "con", None) is not None:
            self.con.free()
            self.con = None
        if getattr(self, "ctx", None) is not None:
            self.ctx.free()
            self.ctx = None

    def update(self, data):
        mujoco.mjv_updateScene(
            self.model,
            data,
            self.option,
            self.perturb,
            self.camera,
            mujoco.mjtCatBit.mjCAT_ALL,
            self.scene,
        )

    def add_geoms(self, data) -> range:
        """The moving links of ``data`` added to the scene; the indices of the added geoms."""
        n0 = self.scene.ngeom
        mujoco.mjv_addGeoms(
            self.model,
            data,
            self.option,
            self.perturb,
            mujoco.mjtCatBit.mjCAT_DYNAMIC,
            self.scene,
        )
        return range(n0, self.scene.ngeom)

    def new_geom(self):
        if self.scene.ngeom >= self.scene.maxgeom:
            raise BioimpError("rendering: the scene holds no more geoms")
        self.scene.ngeom += 1
        return self.scene.geoms[self.scene.ngeom - 1]

    def render(self) -> np.ndarray:
        self.ctx.make_current()
        mujoco.mjr_render(self.rect, self.scene, self.con)
        mujoco.mjr_readPixels(self.pixels, None, self.rect, self.con)
        return self.pixels[::-1].copy()  # OpenGL's rows run bottom-up


@dataclasses.dataclass(frozen=True)
class Scales:
    """The video's fixed drawing scales."""

    ellipsoid_m_per_n_m: float  # m of semi-axis per N/m of stiffness eigenvalue
    arrow_m_per_n: float  # m of arrow per N of force


class Frames:
    """The frames of a `Clip`: the scene at a sample built (`scene_at`), or drawn (`image_at`).

    A context manager: it holds an OpenGL context until closed.
    """

    def __init__(self, clip: Clip, width: int, height: int, speed: float = 1.0):
        self.clip = clip
        self.speed = speed
        self.site = robots.end_effector_site(clip.model)
        self.data = mujoco.MjData(clip.model)
        self.ghost = mujoco.MjData(clip.model)
        self.scales = _scales(clip, self.data)
        self.body_joint = _body_joints(clip.model)
        self._decor = None  # the caption's font and colour bar, made for one frame size
        self.renderer = _Renderer(clip.model, width, height)
        self.force_drawn = clip.wrench is not None and bool(
            np.any(np.linalg.norm(clip.wrench[:, :3], axis=1) > FORCE_SHOWN_N)
        )
        _aim(self.renderer.camera, clip, self.data)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        self.renderer.close()

    def scene_at(self, i: int):
        """Build the scene of sample ``i``; returns what it drew, by scene geom index:
        ``{"links": {index: joint}, "ghost": range of indices, "ellipsoid": (index, semi-axes
        (m), axes (3, 3), stiffness (3, 3) N/m), "arrow": index or None}``."""
        c, r, m = self.clip, self.renderer, self.clip.model
        self.data.qpos[:] = c.q[i]
        mujoco.mj_kinematics(m, self.data)
        mujoco.mj_comPos(m, self.data)
        r.update(self.data)
        colours = joint_colours(c.k[i], c.k_range)
        links = {}
        for g in range(r.scene.ngeom):
            geom = r.scene.geoms[g]
            if geom.objtype != mujoco.mjtObj.mjOBJ_GEOM or geom.objid < 0:
                continue
            joint = self.body_joint[m.geom_bodyid[geom.objid]]
            if joint is None:
                if m.geom_bodyid[geom.objid] > 0:
                    geom.rgba[:] = HAND_RGBA
                continue
            geom.rgba[:] = colours[joint]
            links[g] = joint
        self.ghost.qpos[:] = c.x_r[i]
        mujoco.mj_kinematics(m, self.ghost)
        ghost = r.add_geoms(self.ghost)
        for g in ghost:  # a shell a little larger: no z-fighting where it meets the arm
            r.scene.geoms[g].rgba[:] = GHOST_RGBA
            r.scene.geoms[g].size[:] *= GHOST_INFLATE
        stiffness = endpoint_stiffness(m, self.data, c.k[i], self.site)
        radii, axes = ellipsoid(stiffness, self.scales.ellipsoid_m_per_n_m)
        site_pos = self.data.site_xpos[self.site].copy()
        geom = r.new_geom()
        mujoco.mjv_initGeom(
            geom,
            mujoco.mjtGeom.mjGEOM_ELLIPSOID,
            radii,
            site_pos,
            axes.flatten(),
            np.asarray(ELLIPSOID_RGBA, np.float32),
        )
        drawn = {
            "links": links,
            "ghost": ghost,
            "ellipsoid": (r.scene.ngeom - 1, radii, axes, stiffness),
            "arrow": None,
        }
        force = None if c.wrench is None else c.wrench[i, :3]
        if force is not None and np.linalg.norm(force) > FORCE_SHOWN_N:
            geom = r.new_geom()
            mujoco.mjv_initGeom(
                geom,
                mujoco.mjtGeom.mjGEOM_ARROW,
                np.zeros(3),
                np.zeros(3),
                np.eye(3).flatten(),
                np.asarray(ARROW_RGBA, np.float32),
            )
            mujoco.mjv_connector(
                geom,
                mujoco.mjtGeom.mjGEOM_ARROW,
                ARROW_WIDTH_M,
                site_pos,
                site_pos + force * self.scales.arrow_m_per_n,
            )
            drawn["arrow"] = r.scene.ngeom - 1
        return drawn

    def image_at(self, i: int, t: float | None = None) -> np.ndarray:
        """The (H, W, 3) uint8 frame of sample ``i``, captioned with time ``t`` (default the
        sample's)."""
        self.scene_at(i)
        t = self.clip.times[i] if t is None else t
        return self.caption(self.renderer.render(), i, t)

    def caption(self, image: np.ndarray, i: int, t: float) -> np.ndarray:
        """The time, phase and force top left, the title and scales top right, the K colour
        bar at the bottom: drawn into the image (PIL), so any GL backend shows the same."""
        from PIL import Image, ImageDraw

        c, (h, w) = self.clip, image.shape[:2]
        if self._decor is None or self._decor[0] != (h, w):
            self._decor = ((h, w), _font(max(8, h // 30)), _bar(w, h))
        _, font, (bar, x0, y0) = self._decor
        pad = max(2, h // 80)
        image = image.copy()
        image[y0 : y0 + bar.shape[0], x0 : x0 + bar.shape[1]] = bar
        picture = Image.fromarray(image)
        draw = ImageDraw.Draw(picture)
        left = [f"t = {t:.2f} s  (x{self.speed:g})"]
        if c.phase is not None:
            left.append(f"DMP phase s = {c.phase[i]:.3f}")
        if c.wrench is not None:
            left.append(f"|F| at the hand = {np.linalg.norm(c.wrench[i, :3]):.1f} N")
        draw.multiline_text((pad, pad), "\n".join(left), fill="white", font=font)
        right = [c.title] if c.title else []
        right.append(
            f"stiffness ellipsoid: {_fmt_scale(self.scales.ellipsoid_m_per_n_m, 'N/m')}"
        )
        if self.force_drawn:
            right.append(f"force arrow: {_fmt_scale(self.scales.arrow_m_per_n, 'N')}")
        right.append("ghost: reference pose")
        draw.multiline_text(
            (w - pad, pad),
            "\n".join(right),
            fill="white",
            font=font,
            anchor="ra",
            align="right",
        )
        _bar_labels(draw, (w, h), (x0, y0, bar.shape[1], bar.shape[0]), c.k_range, font)
        return np.asarray(picture)


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # a Pillow without FreeType: its fixed bitmap font
        return ImageFont.load_default()


def _fmt_scale(m_per_unit: float, unit: str) -> str:
    return f"{SCALE_LENGTH_M * 100:g} cm = {SCALE_LENGTH_M / m_per_unit:g} {unit}"


def _bar(w: int, h: int):
    """The K colour bar's pixels (rows, columns, 3) and its top-left corner (x, y)."""
    from matplotlib import colormaps

    x0, x1 = int(0.2 * w), int(0.8 * w)
    rows = max(2, h // 40)
    y0 = h - max(2, h // 80) - max(8, h // 30) - 2 - rows
    colours = colormaps[COLORMAP]((np.arange(x1 - x0) + 0.5) / max(1, x1 - x0))
    pixels = np.round(255 * colours[None, :, :3]).astype(np.uint8)
    return np.repeat(pixels, rows, axis=0), x0, y0


def _bar_labels(draw, size, box, k_range, font):
    """The colour bar's ends and middle labelled below it."""
    x0, y0, width, rows = box
    lo, hi = k_range
    middle = math.sqrt(lo * hi) if lo > 0 else 0.5 * (lo + hi)
    scale = "log" if lo > 0 else "linear"
    y = y0 + rows + 2
    draw.text((x0, y), f"{lo:g}", fill="white", font=font, anchor="la")
    draw.text((x0 + width, y), f"{hi:g}", fill="white", font=font, anchor="ra")
    draw.text(
        (x0 + width // 2, y),
        f"{middle:.3g}   joint stiffness K (N m/rad, {scale})",
        fill="white",
        font=font,
        anchor="ma",
    )


def _body_joints(model) -> list:
    """Per body: the joint whose K colours it, its own (the last, where it has several); None
    for a body without a joint (the world, a fixed mount, a hand past the last joint)."""
    out = [None] * model.nbody
    for b in range(1, model.nbody):
        if model.body_jntnum[b] > 0:
            out[b] = int(model.body_jntadr[b] + model.body_jntnum[b] - 1)
    return out


def _scales(clip: Clip, data) -> Scales:
    """Scales of 1, 2 or 5 times a power of ten that draw the run's largest stiffness
    eigenvalue and force at about `ELLIPSOID_REACH_M` and `ARROW_REACH_M`."""
    m = clip.model
    site = robots.end_effector_site(m)
    picks = np.unique(
        np.linspace(0, len(clip.times) - 1, min(64, len(clip.times))).astype(int)
    )
    biggest = 0.0
    for i in picks:
        data.qpos[:] = clip.q[i]
        mujoco.mj_kinematics(m, data)
        mujoco.mj_comPos(m, data)
        values = np.linalg.eigvalsh(endpoint_stiffness(m, data, clip.k[i], site))
        if np.all(np.isfinite(values)):
            biggest = max(biggest, float(values.max()))
    per_legend = nice_step(max(biggest, 1e-9) * SCALE_LENGTH_M / ELLIPSOID_REACH_M)
    force = 0.0
    if clip.wrench is not None:
        force = float(np.max(np.linalg.norm(clip.wrench[:, :3], axis=1)))
    per_legend_f = nice_step(max(force, 1e-9) * SCALE_LENGTH_M / ARROW_REACH_M)
    return Scales(SCALE_LENGTH_M / per_legend, SCALE_LENGTH_M / per_legend_f)


def _aim(camera, clip: Clip, data) -> None:
    """One camera for the whole video: looking at the middle of everything the arm and its
    reference sweep through, from the front and the arm's side, slightly above."""
    m = clip.model
    points = []
    picks = np.unique(
        np.linspace(0, len(clip.times) - 1, min(32, len(clip.times))).astype(int)
    )
    for angles in (clip.q, clip.x_r):
        for i in picks:
            data.qpos[:] = angles[i]
            mujoco.mj_kinematics(m, data)
            points.append(data.xpos[1:].copy())
            points.append(data.site_xpos.copy())
    points = np.concatenate(points)
    lo, hi = points.min(axis=0), points.max(axis=0)
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:] = 0.5 * (lo + hi)
    camera.distance = 1.25 * max(float(np.linalg.norm(hi - lo)), 0.3)
    camera.azimuth = _azimuth(clip)
    camera.elevation = ELEVATION_DEG


def _azimuth(clip: Clip) -> float:
    """`AZIMUTH_DEG`; or, where the external force has a horizontal part, the view across its
    main horizontal direction nearest `AZIMUTH_DEG`: the arrow seen from the side, not
    end-on."""
    if clip.wrench is None:
        return AZIMUTH_DEG
    horizontal = clip.wrench[:, :2]
    if not np.any(np.linalg.norm(horizontal, axis=1) > FORCE_SHOWN_N):
        return AZIMUTH_DEG
    main = np.linalg.svd(horizontal, full_matrices=False)[2][0]
    along = math.degrees(math.atan2(main[1], main[0]))
    return min(
        ((along + 90.0) % 360.0, (along - 90.0) % 360.0),
        key=lambda a: abs((a - AZIMUTH_DEG + 180.0) % 360.0 - 180.0),
    )


# --- writing ----------------------------------------------------------------------------------


def _target(out_dir: str, name: str) -> str:
    """``out_dir/name`` for writing: every folder from ``out_dir`` down is a real directory, not
    a symbolic link (a link would lead the file out of ``out_dir``)."""
    path = os.path.join(out_dir, name)
    folder = out_dir
    for part in os.path.dirname(name).split(os.sep) if os.path.dirname(name) else ():
        folder = os.path.join(folder, part)
        if os.path.islink(folder):
            raise BioimpError(
                f"out: {folder} is a symbolic link; a video is written only inside {out_dir}"
            )
    if os.path.islink(path) or (os.path.exists(path) and not os.path.isfile(path)):
        raise BioimpError(f"out: {path} exists and is not a plain file; move it away")
    return path


def write(
    clip: Clip,
    out_dir,
    options: VideoOptions | None = None,
    video_name: str = VIDEO_FILE,
    strip_name: str = STRIP_FILE,
) -> list[str]:
    """Render ``clip`` into ``out_dir/video_name`` (H.264 MP4) and ``out_dir/strip_name`` (a
    PNG of `VideoOptions.strip_frames` frames side by side, evenly spaced from the first to the
    last). Each file is written to a temporary file in its folder and renamed when complete;
    on any error nothing is left.

    Returns:
      The two paths.

    Raises:
      BioimpError: no encoder or GL context (`check_available`), a bad option or output path.
    """
    options = options or VideoOptions()
    out_dir = os.path.abspath(os.fspath(out_dir))
    if not os.path.isdir(out_dir):
        raise BioimpError(f"out: {out_dir} is not an existing directory")
    video_path = _target(out_dir, video_name)
    strip_path = _target(out_dir, strip_name)
    ffmpeg = _encoder()
    times = options.frame_times(clip.duration)
    tmp = None
    try:
        # the GL context first: refused there, nothing (not even a folder) is made
        with Frames(clip, options.width, options.height, options.speed) as frames:
            for path in (video_path, strip_path):
                os.makedirs(os.path.dirname(path), exist_ok=True)
            fd, tmp = tempfile.mkstemp(
                prefix=f".{os.path.basename(video_path)}.",
                suffix=".tmp",  # .NAME.<random>.tmp, as provenance.write_bytes names its own
                dir=os.path.dirname(video_path),
            )
            os.close(fd)
            writer = ffmpeg.write_frames(
                tmp,
                (options.width, options.height),
                fps=options.fps,
                codec="libx264",
                pix_fmt_in="rgb24",
                pix_fmt_out="yuv420p",
                macro_block_size=1,
                ffmpeg_log_level="error",
                output_params=["-movflags", "+faststart", "-f", "mp4"],
            )
            with _exec_ffmpeg():
                writer.send(None)  # starts ffmpeg
            try:
                for t in times:
                    writer.send(frames.image_at(clip.index(t), t))
            finally:
                writer.close()
            picks = np.linspace(0.0, clip.times[-1], options.strip_frames)
            strip = np.concatenate(
                [frames.image_at(clip.index(t), t) for t in picks], axis=1
            )
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        provenance.write_bytes(strip_path, _png(strip))
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, video_path)
    except BaseException:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return [video_path, strip_path]


@contextlib.contextmanager
def _exec_ffmpeg():
    """Quiet JAX's warning about os.fork in a threaded process: subprocess forks only to
    exec ffmpeg at once, which runs none of the parent's threads' code."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", r"os\.fork\(\) was called", RuntimeWarning)
        yield


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _png(image: np.ndarray) -> bytes:
    import io

    from PIL import Image  # matplotlib's own dependency

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG", optimize=True)
    return buffer.getvalue()


def read_back(path) -> dict:
    """What an MP4 holds: ``{"frames": count, "size": (w, h), "fps": ..., "duration": s}``
    (ffmpeg's reading of the file)."""
    ffmpeg = _encoder()
    reader = ffmpeg.read_frames(os.fspath(path))
    with _exec_ffmpeg():
        meta = reader.__next__()
    count = sum(1 for _ in reader)
    return {
        "frames": count,
        "size": tuple(meta["size"]),
        "fps": float(meta["fps"]),
        "duration": float(meta["duration"]),
    }


# --- which run ----------------------------------------------------------------------------


FIT_LABELS = {"before": "initial_values", "after": "fitted_values"}


def _id_listing(ids: np.ndarray) -> str:
    ids = np.sort(np.asarray(ids, np.int64))
    if len(ids) and ids[-1] - ids[0] + 1 == len(ids):
        return f"{ids[0]} to {ids[-1]}" if len(ids) > 1 else f"{ids[0]}"
    shown = ", ".join(str(i) for i in ids[:10])
    return shown + (f" and {len(ids) - 10} more" if len(ids) > 10 else "")


def sweep_config_id(table, config) -> int:
    """The config id ``config`` names in a sweep's results: an id, or ``"best"`` (lowest score).

    Raises:
      BioimpError: not an id the results hold (the message lists those that exist), or
        ``"best"`` where every configuration failed.
    """
    from bioimp import sweep

    ids = table["config_id"].to_numpy()
    if str(config).strip().lower() == "best":
        top = sweep.results.best(table, 1)
        if not top.num_rows:
            raise BioimpError(
                "--video: every configuration failed (score inf), so none is best; name one "
                f"by its id ({_id_listing(ids)})"
            )
        return int(top["config_id"][0].as_py())
    try:
        cid = int(str(config).strip())
    except ValueError:
        cid = None
    if cid is None or cid not in set(ids.tolist()):
        raise BioimpError(
            f"--video: {config!r} is not a configuration of this sweep; give best or one of "
            f"the config ids {_id_listing(ids)}"
        )
    return cid


def sweep_clip(out_dir, config) -> tuple[Clip, dict]:
    """One configuration of a finished sweep, simulated again on the C backend from the axis
    values its results store, with traces.

    Args:
      out_dir: the sweep's output directory (its sweep.json, spec.toml and results/).
      config: a config id, or ``"best"``.

    Returns:
      The `Clip`, and ``{"config_id", "stored": {rmse, effort, score}, "simulated": {rmse,
      effort}}`` (the stored metrics are those of the sweep's own backend).

    Raises:
      BioimpError: not a sweep directory, an unknown id (listing the ids there), or a spec copy
        that is not the one the results were computed with.
    """
    from bioimp import reproduce, sim, sweep
    from bioimp.sweep import plan as planning
    from bioimp.sweep import store

    out_dir = os.fspath(out_dir)
    meta = sweep.results.metadata(out_dir)
    table = sweep.results.load(out_dir)
    cid = sweep_config_id(table, config)
    copy_path = os.path.join(out_dir, store.SPEC_COPY)
    if not os.path.isfile(copy_path):
        raise BioimpError(
            f"out: {copy_path} not found; it names the sweep's task and gains"
        )
    spec = sweep.spec.load(copy_path)
    if spec.hash(meta["backend"]) != meta["spec_hash"]:
        raise BioimpError(
            f"out: {copy_path} is not the spec of {os.path.join(out_dir, store.MANIFEST)} "
            f"(hash {spec.hash(meta['backend'])}, the results' {meta['spec_hash']}: another "
            "spec, a changed task file or bioimp version, or JAX_ENABLE_X64 set otherwise "
            "than the sweep's)"
        )
    plan = planning.make(spec, backend="mujoco", chunk_size=1)
    row = table.filter(np.asarray(table["config_id"].to_numpy() == cid)).to_pylist()[0]
    one = dataclasses.replace(
        plan,
        values={name: np.array([row[name]], float) for name in plan.values},
        n_configs=1,
        chunk_size=1,
    )
    _, gains, goal, tau, weights, plant = planning.chunk_inputs(
        one, planning.Chunk(0, 1), pad=False
    )
    every = reproduce.trace_every(plan.n_steps)  # as a reproduction's traces
    result = sim.simulate(
        plan.model,
        plan.reference,
        gains,
        n_steps=plan.n_steps,
        backend="mujoco",
        force=plan.profiles,
        force_weights=weights,
        goal=goal,
        tau=tau,
        plant=plant,
        trace_every=every,
    )
    dt = float(plan.model.opt.timestep)
    times = np.arange(plan.n_steps // every) * every * dt
    wrench = None
    if plan.profiles is not None:
        wrench = np.einsum("k,ktj->tj", np.asarray(weights)[0], plan.profiles)[::every]
    made = clip(
        plan.model,
        result.traces,
        times,
        k_range=gains_k_range(gains),
        duration=plan.n_steps * dt,
        wrench=wrench,
        phase=dmp_phase(plan.task, times, None if tau is None else np.asarray(tau)[0]),
        title=f"{spec.name}: configuration {cid}",
    )
    m = {
        k: float(np.asarray(v).reshape(-1)[0])
        for k, v in result.metrics.items()
        if np.asarray(v).size == 1
    }
    info = {
        "config_id": cid,
        "stored": {k: float(row[k]) for k in ("rmse", "effort", "score")},
        "simulated": {k: m[k] for k in ("rmse", "effort")},
        "stored_backend": meta["backend"],
    }
    return made, info


def fit_clip(out_dir, which: str) -> Clip:
    """A finished fit's best start with its initial (``"before"``) or fitted (``"after"``)
    gains, run as its before.png / after.png are: the task (shortened to the fit's horizon) on
    the C backend, from the values fit.json records.

    Raises:
      BioimpError: not a finished fit directory, ``which`` not before/after, or a spec copy
        that is not the fit's.
    """
    import json

    from bioimp import fit, reproduce

    if which not in FIT_LABELS:
        raise BioimpError(
            f"--video: a fit directory's videos are {' or '.join(FIT_LABELS)}, got {which!r}"
        )
    out_dir = os.fspath(out_dir)
    meta_path = os.path.join(out_dir, "fit.json")
    copy_path = os.path.join(out_dir, "spec.toml")
    try:
        with open(meta_path, encoding="utf-8") as fh:
            meta = json.load(fh)
        values = meta[FIT_LABELS[which]]
        spec_hash = meta["spec_hash"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise BioimpError(
            f"out: {meta_path} is not a finished fit's record ({type(err).__name__}: {err})"
        ) from None
    if not os.path.isfile(copy_path):
        raise BioimpError(
            f"out: {copy_path} not found; it names the fit's task and gains"
        )
    spec = fit.spec.load(copy_path)
    if spec.hash() != spec_hash:
        raise BioimpError(
            f"out: {copy_path} is not the spec of {meta_path} (hash {spec.hash()}, the fit's "
            f"{spec_hash}: another spec, a changed task file or bioimp version, or "
            "JAX_ENABLE_X64 set otherwise than the fit's)"
        )
    problem = fit.run.problem_of(spec)
    missing = [n for n in problem.names if n not in values]
    if missing:
        raise BioimpError(
            f"out: {meta_path} has no {which} value of {', '.join(missing)}"
        )
    fields = fit.run.fitted_fields(
        problem, np.array([values[n] for n in problem.names], float)
    )
    task = problem.task
    task = dataclasses.replace(task, gains={**task.gains, **spec.fixed, **fields})
    if problem.n_steps != task.n_steps:
        n = problem.n_steps
        force = None if task.force is None else task.force[:n]
        task = dataclasses.replace(task, duration=n / task.control_rate, force=force)
    rep = reproduce.run(task, backend="mujoco")
    label = "initial" if which == "before" else "fitted"
    return from_reproduction(rep, title=f"{spec.name}: {label} gains ({which})")


def _is_number(v) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(
        v, bool
    )


def _is_int(v) -> bool:
    return isinstance(v, int | np.integer) and not isinstance(v, bool)
