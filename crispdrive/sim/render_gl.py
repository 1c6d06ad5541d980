"""Multi-camera rasteriser on moderngl (OpenGL 3.3 core, headless EGL): RGB images and semantic masks.

All N cameras of a rig are drawn into ONE framebuffer: an atlas of N viewports stacked vertically (camera ``i``
occupies framebuffer rows ``[i*H, (i+1)*H)``), read back once per frame. Two colour attachments are written in the
same pass: RGBA8 (shaded colour) and R8 (the ``Semantic`` class id, flat, no lighting).

Geometry, per camera and frame:

* a background pass (one full-atlas triangle): every pixel whose viewing ray points below the horizon gets the
  ground colour, the others a sky gradient; both are class BACKGROUND. This is the z = 0 ground plane seen from the
  mount height, extended to the true horizon (a finite quad would leave a sky-coloured gap under the horizon
  beyond the far plane);
* the episode's ``StaticScene`` triangles (uploaded once by ``set_static``; their z, e.g. 0.01 for road and 0.02
  for markings, keeps them above the ground);
* the ``Boxes``, drawn instanced from one unit-cube mesh; per-instance centre/size/yaw/colour/class come from a
  preallocated instance buffer that grows when needed. Faces are shaded with a fixed directional "sun" (wrapped
  Lambert) so box shapes read well even at 64x64.

Frames: the world (= highway-env, CARLA) frame is left-handed (x forward, y right, z up). The vertex shaders get a
single world-to-clip matrix per camera = P @ V @ W, where W is world-to-ego (from the ``EgoPose``), V is
ego-to-camera (the inverse of ``CameraRig.extrinsics()``, OpenCV camera axes x right / y down / z forward) and P
is built from ``CameraRig.intrinsics()`` (so the projection agrees with the pinhole model exactly). Since the
camera's y axis points down, clip-space y grows towards the bottom of the image, which puts image row 0 in the
framebuffer's first row: the read-back buffer is already upright and each camera's image is a contiguous block,
so ``(N*H, W, C)`` reshapes to ``(N, H, W, C)`` without a copy.

Processes: the GL context is created lazily on the first ``set_static``/``render`` call, never at import or in
``__init__``, so an unused renderer (or an env constructor that holds one) pickles fine; pickling a renderer keeps
only its rig and static scene (the copy creates its own context when first used). A renderer whose context exists
must NOT be shared across processes (GL contexts do not survive fork): create it in the process that uses it
(e.g. inside each AsyncVectorEnv worker's env). Using a renderer in a process other than the one that created its
context raises ``RuntimeError``. Moreover, once a process has created any context, children it *forks* cannot
create one at all (EGL hangs; ``create_context`` raises instead): either keep the parent GL-free until the workers
are started, or start them with ``spawn``/``forkserver``. Several renderers can coexist in one process: each call
makes its own context current and restores the previous one.

Why one module of this length: the shader sources, the GL objects linked from them and the passes that draw with
them share one context's lifecycle (created lazily, released together, never across processes).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from crispdrive.sim.cameras import CameraRig
from crispdrive.sim.scene import Boxes, EgoPose, StaticScene

NEAR_M = 0.1
FAR_M = 150.0
SKY_HORIZON_RGB = (0.72, 0.83, 0.94)
SKY_ZENITH_RGB = (0.38, 0.60, 0.88)
GROUND_RGB = (0.36, 0.42, 0.31)
# Direction towards the sun in the world frame (x fwd, y right, z up): from ahead, to the left, high.
SUN_DIR = np.array([0.30, -0.45, 0.84], dtype=np.float64)
SUN_DIR /= np.linalg.norm(SUN_DIR)

_INSTALL_HINT = (
    "Headless OpenGL needs EGL with an OpenGL 3.3 driver. On Debian/Ubuntu install Mesa's software/GPU drivers: "
    "`apt-get install libegl1 libgl1-mesa-dri libegl-mesa0` (llvmpipe works without a GPU), or install an NVIDIA "
    "driver that ships EGL (libEGL_nvidia). The pure-NumPy top-down renderer "
    "(crispdrive.sim.render_bev.render_bev) works without any OpenGL."
)


# pid of the process that first created a GL context through create_context (inherited by forked children)
_GL_INIT_PID: int | None = None


PROGRAM_TRIES = 3


def _program(ctx: Any, vertex_shader: str, fragment_shader: str, uniforms: tuple[str, ...]) -> Any:
    """A linked program with every uniform the renderer sets. Once (the fault suite, kill tests beside it) llvmpipe
    linked one without a uniform — a KeyError deep in moderngl, cause unknown: compile again (a warning), then name it."""
    import warnings

    for attempt in range(1, PROGRAM_TRIES + 1):
        prog = ctx.program(vertex_shader=vertex_shader, fragment_shader=fragment_shader)
        missing = [u for u in uniforms if u not in prog]
        if not missing:
            return prog
        prog.release()
        if attempt < PROGRAM_TRIES:
            warnings.warn(f"the OpenGL driver linked a camera shader without its uniform(s) {', '.join(missing)} "
                          f"(try {attempt} of {PROGRAM_TRIES}); compiling it again", RuntimeWarning, stacklevel=3)
    raise RuntimeError(f"the OpenGL driver ({ctx.info.get('GL_RENDERER', '?')}) links the camera shader without its "
                       f"uniform(s) {', '.join(missing)} after {PROGRAM_TRIES} tries; if Mesa's shader cache is "
                       "damaged, remove it (~/.cache/mesa_shader_cache) or run with MESA_SHADER_CACHE_DISABLE=true")


def create_context(backend: str | None = "egl") -> Any:
    """Create a standalone (headless) moderngl context, OpenGL >= 3.3.

    ``backend="egl"`` (default) needs no display. ``backend=None`` lets moderngl pick its platform default
    (GLX/X11 on Linux). Raises ``RuntimeError`` with installation advice if no context can be created, and also
    (instead of hanging) in a process *forked* from one that had already created a context: EGL/Mesa state does
    not survive fork, and creating a context there blocks forever, even if the parent released its context.
    """
    global _GL_INIT_PID
    pid = os.getpid()
    if _GL_INIT_PID is not None and _GL_INIT_PID != pid:
        raise RuntimeError(
            f"process {pid} was forked from process {_GL_INIT_PID}, which had already created an OpenGL/EGL context; "
            "creating a context after such a fork hangs (EGL driver state does not survive fork). Start worker "
            "processes with the 'spawn' or 'forkserver' method (e.g. gymnasium AsyncVectorEnv(..., "
            "context='spawn')), or make sure the parent renders nothing before it forks."
        )
    try:
        import moderngl
    except Exception as e:  # pragma: no cover - moderngl is a hard dependency
        raise RuntimeError(f"moderngl could not be imported ({e}). `pip install moderngl glcontext`. ") from e
    kwargs: dict[str, Any] = {"require": 330}
    if backend is not None:
        kwargs["backend"] = backend
    try:
        ctx = moderngl.create_standalone_context(**kwargs)
        _GL_INIT_PID = pid
        return ctx
    except Exception as e:
        raise RuntimeError(
            f"could not create a headless OpenGL context (backend={backend!r}): {type(e).__name__}: {e}. "
            + _INSTALL_HINT
        ) from e


@dataclass
class RenderOutput:
    """rgb: (N, H, W, 3) uint8; semantic: (N, H, W) uint8 ``Semantic`` ids, or None if not requested.
    Row 0 is the top of each image; camera order is the rig's."""

    rgb: np.ndarray
    semantic: np.ndarray | None = None


# ---------------------------------------------------------------------------------------------------------------
# Matrices


def world_to_ego_matrix(ego: EgoPose) -> np.ndarray:
    """(4, 4) float64 homogeneous world-to-ego transform (both frames x fwd, y right, z up)."""
    c, s = np.cos(ego.yaw), np.sin(ego.yaw)
    m = np.eye(4)
    m[0, :2] = (c, s)
    m[1, :2] = (-s, c)
    m[0, 3] = -(c * ego.x + s * ego.y)
    m[1, 3] = s * ego.x - c * ego.y
    return m


def ego_to_clip_matrices(rig: CameraRig, near: float = NEAR_M, far: float = FAR_M) -> np.ndarray:
    """(N, 4, 4) float64: ego frame -> OpenGL clip space for each camera, consistent with the rig's
    ``extrinsics()``/``intrinsics()`` (row 0 of the image maps to the lowest window y of its viewport)."""
    ext = rig.extrinsics().astype(np.float64)
    ks = rig.intrinsics().astype(np.float64)
    w, h = rig.width, rig.height
    out = np.empty((rig.num_cameras, 4, 4))
    for i in range(rig.num_cameras):
        r, t = ext[i, :, :3], ext[i, :, 3]
        view = np.eye(4)
        view[:3, :3] = r.T
        view[:3, 3] = -r.T @ t
        k = ks[i]
        proj = np.zeros((4, 4))
        proj[0, 0] = 2.0 * k[0, 0] / w
        proj[0, 2] = 2.0 * k[0, 2] / w - 1.0
        proj[1, 1] = 2.0 * k[1, 1] / h
        proj[1, 2] = 2.0 * k[1, 2] / h - 1.0
        proj[2, 2] = (far + near) / (far - near)
        proj[2, 3] = -2.0 * far * near / (far - near)
        proj[3, 2] = 1.0
        out[i] = proj @ view
    return out


def background_ray_matrices(rig: CameraRig) -> np.ndarray:
    """(N, 3, 3) float64: maps (ndc_x, ndc_y, 1) of a camera's viewport to an ego-frame ray direction."""
    ext = rig.extrinsics().astype(np.float64)
    ks = rig.intrinsics().astype(np.float64)
    w, h = rig.width, rig.height
    out = np.empty((rig.num_cameras, 3, 3))
    for i in range(rig.num_cameras):
        k = ks[i]
        # ndc = 2*u/W - 1 with u = fx*x/z + cx  =>  x/z = ((ndc + 1) * W/2 - cx) / fx
        a = np.array(
            [
                [w / (2 * k[0, 0]), 0.0, (w / 2 - k[0, 2]) / k[0, 0]],
                [0.0, h / (2 * k[1, 1]), (h / 2 - k[1, 2]) / k[1, 1]],
                [0.0, 0.0, 1.0],
            ]
        )
        out[i] = ext[i, :, :3] @ a
    return out


def _unit_cube() -> np.ndarray:
    """(36, 6) float32: position in [-0.5, 0.5]^3 and face normal, 2 triangles per face."""
    faces = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis] = sign
            u = np.zeros(3)
            v = np.zeros(3)
            u[(axis + 1) % 3] = 1.0
            v[(axis + 2) % 3] = 1.0
            if sign < 0:
                u, v = v, u  # keep a consistent winding seen from outside
            c = 0.5 * n
            quad = [c - 0.5 * u - 0.5 * v, c + 0.5 * u - 0.5 * v, c + 0.5 * u + 0.5 * v, c - 0.5 * u + 0.5 * v]
            for idx in (0, 1, 2, 0, 2, 3):
                faces.append(np.concatenate([quad[idx], n]))
    return np.asarray(faces, dtype=np.float32)


_STATIC_VS = """
#version 330
uniform mat4 u_mvp;
uniform vec3 u_offset;
in vec3 in_pos;
in vec3 in_color;
in float in_cls;
out vec3 v_color;
flat out float v_cls;
void main() {
    gl_Position = u_mvp * vec4(in_pos + u_offset, 1.0);
    v_color = in_color;
    v_cls = in_cls;
}
"""

_BOX_VS = """
#version 330
uniform mat4 u_mvp;
uniform vec3 u_sun;
in vec3 in_vert;
in vec3 in_normal;
in vec3 i_center;
in vec3 i_size;
in float i_yaw;
in vec3 i_color;
in float i_cls;
out vec3 v_color;
flat out float v_cls;
void main() {
    float c = cos(i_yaw);
    float s = sin(i_yaw);
    vec3 p = in_vert * i_size;
    vec3 w = i_center + vec3(c * p.x - s * p.y, s * p.x + c * p.y, p.z);
    vec3 n = vec3(c * in_normal.x - s * in_normal.y, s * in_normal.x + c * in_normal.y, in_normal.z);
    float shade = 0.35 + 0.65 * (0.5 + 0.5 * dot(n, u_sun));
    gl_Position = u_mvp * vec4(w, 1.0);
    v_color = i_color * shade;
    v_cls = i_cls;
}
"""

_BG_VS = """
#version 330
out vec2 v_xy;
void main() {
    // one triangle covering the whole atlas
    vec2 p = vec2(float((gl_VertexID & 1) << 2) - 1.0, float((gl_VertexID & 2) << 1) - 1.0);
    gl_Position = vec4(p, 0.0, 1.0);
}
"""

_BG_FS = """
#version 330
uniform mat3 u_ray[8];     // per camera: (ndc_x, ndc_y, 1) -> ego-frame ray direction
uniform vec2 u_size;       // viewport size in pixels
uniform vec3 u_sky_horizon;
uniform vec3 u_sky_zenith;
uniform vec3 u_ground;
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_sem;
void main() {
    int cam = int(gl_FragCoord.y / u_size.y);
    vec2 ndc = vec2(gl_FragCoord.x / u_size.x, (gl_FragCoord.y - float(cam) * u_size.y) / u_size.y) * 2.0 - 1.0;
    vec3 d = normalize(u_ray[cam] * vec3(ndc, 1.0));
    vec3 c = d.z < 0.0 ? u_ground : mix(u_sky_horizon, u_sky_zenith, sqrt(clamp(d.z, 0.0, 1.0)));
    f_color = vec4(c, 1.0);
    f_sem = 0.0;
}
"""

_FS = """
#version 330
in vec3 v_color;
flat in float v_cls;
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_sem;
void main() {
    f_color = vec4(v_color, 1.0);
    f_sem = v_cls / 255.0;
}
"""

_INSTANCE_FLOATS = 11  # center 3, size 3, yaw 1, color 3, class 1


class MultiCameraRenderer:
    """Render a ``CameraRig``'s images (and optionally semantic masks) of a scene with OpenGL.

    >>> with MultiCameraRenderer(CameraRig.bench2drive()) as r:
    ...     r.set_static(scene)                   # once per episode
    ...     out = r.render(ego, boxes, semantic=True)  # out.rgb (N,H,W,3), out.semantic (N,H,W)

    The GL context is created lazily (first ``set_static``/``render``) in the calling process; see the module
    docstring about processes.
    """

    def __init__(self, rig: CameraRig, backend: str | None = "egl", initial_capacity: int = 64) -> None:
        if not isinstance(rig, CameraRig):
            raise TypeError(f"rig must be a CameraRig, got {type(rig).__name__}")
        self.rig = rig
        self.backend = backend
        self._initial_capacity = max(1, int(initial_capacity))
        self._static: StaticScene = StaticScene.empty()
        self._static_dirty = True
        self._ctx: Any = None
        self._pid: int | None = None
        self._objs: dict[str, Any] = {}
        n, (h, w) = rig.num_cameras, rig.resolution
        self._n, self._h, self._w = n, h, w
        self._ego_to_clip = ego_to_clip_matrices(rig)

    # -- pickling / lifetime ---------------------------------------------------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        return {"rig": self.rig, "backend": self.backend, "static": self._static, "cap": self._initial_capacity}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["rig"], state["backend"], state["cap"])  # type: ignore[misc]
        self._static = state["static"]

    def __enter__(self) -> "MultiCameraRenderer":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()

    def __del__(self) -> None:
        try:
            self.release()
        except Exception:
            pass

    @property
    def context(self) -> Any:
        """The moderngl context (created on first access)."""
        self._ensure()
        return self._ctx

    def release(self) -> None:
        """Free all GL objects and the context. The renderer can be used again afterwards (it re-initialises)."""
        ctx, self._ctx = self._ctx, None
        objs, self._objs = self._objs, {}
        self._static_dirty = True
        if ctx is None or self._pid != os.getpid():
            return  # never touch a context inherited through fork
        with ctx:  # another renderer's context may be current
            for obj in objs.values():
                try:
                    obj.release()
                except Exception:
                    pass
        ctx.release()

    # -- setup -----------------------------------------------------------------------------------------------
    def _ensure(self) -> None:
        if self._ctx is not None:
            if self._pid != os.getpid():
                raise RuntimeError(
                    f"this MultiCameraRenderer's GL context was created in process {self._pid} but is being used "
                    f"in process {os.getpid()}: GL contexts cannot be shared across processes (fork/spawn). Create "
                    "the renderer inside the process that uses it (e.g. in each vector-env worker), or pickle an "
                    "unused one."
                )
            return
        import moderngl

        ctx = create_context(self.backend)
        self._ctx, self._pid = ctx, os.getpid()
        with ctx:
            self._create_objects(moderngl)

    def _create_objects(self, moderngl: Any) -> None:
        ctx = self._ctx
        o = self._objs
        w, h, n = self._w, self._h, self._n
        o["rgb_rb"] = ctx.renderbuffer((w, n * h), components=4)
        o["sem_rb"] = ctx.renderbuffer((w, n * h), components=1)
        o["depth_rb"] = ctx.depth_renderbuffer((w, n * h))
        o["fbo_all"] = ctx.framebuffer(color_attachments=[o["rgb_rb"], o["sem_rb"]], depth_attachment=o["depth_rb"])
        o["fbo_rgb"] = ctx.framebuffer(color_attachments=[o["rgb_rb"]], depth_attachment=o["depth_rb"])
        o["prog_static"] = _program(ctx, _STATIC_VS, _FS, ("u_mvp",))
        o["prog_box"] = _program(ctx, _BOX_VS, _FS, ("u_mvp", "u_sun"))
        o["prog_box"]["u_sun"].value = tuple(float(v) for v in SUN_DIR)
        o["prog_bg"] = _program(ctx, _BG_VS, _BG_FS, ("u_size", "u_sky_horizon", "u_sky_zenith", "u_ground", "u_ray"))
        bg = o["prog_bg"]
        bg["u_size"].value = (float(w), float(h))
        bg["u_sky_horizon"].value = SKY_HORIZON_RGB
        bg["u_sky_zenith"].value = SKY_ZENITH_RGB
        bg["u_ground"].value = GROUND_RGB
        rays = np.zeros((8, 3, 3), dtype=np.float32)
        rays[:n] = background_ray_matrices(self.rig)
        bg["u_ray"].write(np.ascontiguousarray(rays.transpose(0, 2, 1)).tobytes())
        o["bg_vao"] = ctx.vertex_array(bg, [])
        o["cube_vbo"] = ctx.buffer(_unit_cube().tobytes())
        self._alloc_instances(self._initial_capacity)
        self._moderngl = moderngl
        self._static_dirty = True

    def _alloc_instances(self, capacity: int) -> None:
        ctx, o = self._ctx, self._objs
        for key in ("box_vao", "inst_vbo"):
            if key in o:
                o.pop(key).release()
        self._inst_cap = capacity
        self._inst_np = np.zeros((capacity, _INSTANCE_FLOATS), dtype=np.float32)
        o["inst_vbo"] = ctx.buffer(reserve=capacity * _INSTANCE_FLOATS * 4, dynamic=True)
        o["box_vao"] = ctx.vertex_array(
            o["prog_box"],
            [
                (o["cube_vbo"], "3f 3f", "in_vert", "in_normal"),
                (o["inst_vbo"], "3f 3f 1f 3f 1f /i", "i_center", "i_size", "i_yaw", "i_color", "i_cls"),
            ],
        )

    def set_static(self, scene: StaticScene) -> None:
        """Set the episode's static geometry; uploaded to the GPU once (lazily, on the next render)."""
        if not isinstance(scene, StaticScene):
            raise TypeError(f"scene must be a StaticScene, got {type(scene).__name__}")
        self._static = scene
        self._static_dirty = True

    def _upload_static(self) -> None:
        ctx, o = self._ctx, self._objs
        for key in ("static_vao", "static_vbo"):
            if key in o:
                o.pop(key).release()
        m = self._static.triangles.shape[0]
        self._static_verts = 3 * m
        if m:
            data = np.empty((m, 3, 7), dtype=np.float32)
            data[:, :, 0:3] = self._static.triangles
            data[:, :, 3:6] = self._static.colors[:, None, :]
            data[:, :, 6] = self._static.semantic.astype(np.float32)[:, None]
            o["static_vbo"] = ctx.buffer(data.tobytes())
            o["static_vao"] = ctx.vertex_array(
                o["prog_static"], [(o["static_vbo"], "3f 3f 1f", "in_pos", "in_color", "in_cls")]
            )
        self._static_dirty = False

    # -- rendering -------------------------------------------------------------------------------------------
    def render(self, ego: EgoPose, boxes: Boxes, semantic: bool = False) -> RenderOutput:
        """Render every camera of the rig for the ego pose; returns fresh arrays (safe to keep)."""
        self._ensure()
        # Each call makes this renderer's context current (and restores the previous one afterwards): several
        # renderers, or other moderngl users, can coexist in one process.
        with self._ctx:
            return self._render(ego, boxes, semantic)

    def _render(self, ego: EgoPose, boxes: Boxes, semantic: bool) -> RenderOutput:
        if self._static_dirty:
            self._upload_static()
        mgl, ctx, o = self._moderngl, self._ctx, self._objs
        n, h, w = self._n, self._h, self._w

        k = len(boxes)
        if k > self._inst_cap:
            self._alloc_instances(max(k, 2 * self._inst_cap))
        if k:
            inst = self._inst_np
            inst[:k, 0:3] = boxes.centers
            inst[:k, 3:6] = boxes.sizes
            inst[:k, 6] = boxes.yaws
            inst[:k, 7:10] = boxes.colors
            inst[:k, 10] = boxes.semantic
            o["inst_vbo"].write(inst[:k])

        mvps = self._ego_to_clip @ world_to_ego_matrix(ego)  # (N, 4, 4) world -> clip
        mvps_t = np.ascontiguousarray(mvps.transpose(0, 2, 1), dtype=np.float32)  # column-major for GL

        fbo = o["fbo_all"] if semantic else o["fbo_rgb"]
        fbo.use()
        ctx.viewport = (0, 0, w, n * h)
        ctx.disable(mgl.DEPTH_TEST)
        fbo.clear(depth=1.0)
        o["bg_vao"].render(mgl.TRIANGLES, vertices=3)  # sky + ground, all cameras at once; no depth writes
        ctx.enable(mgl.DEPTH_TEST)
        u_ps, u_pb = o["prog_static"]["u_mvp"], o["prog_box"]["u_mvp"]
        has_static = self._static_verts > 0
        for i in range(n):
            ctx.viewport = (0, i * h, w, h)
            m = mvps_t[i].tobytes()
            if has_static:
                u_ps.write(m)
                o["static_vao"].render(mgl.TRIANGLES)
            if k:
                u_pb.write(m)
                o["box_vao"].render(mgl.TRIANGLES, instances=k)

        rgb = np.empty((n * h, w, 3), dtype=np.uint8)
        fbo.read_into(rgb, components=3, attachment=0, alignment=1)
        sem = None
        if semantic:
            sem = np.empty((n * h, w), dtype=np.uint8)
            fbo.read_into(sem, components=1, attachment=1, alignment=1)
            sem = sem.reshape(n, h, w)
        return RenderOutput(rgb=rgb.reshape(n, h, w, 3), semantic=sem)
