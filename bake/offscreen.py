"""Headless rendering for the bake side: pyrender on OSMesa, set up once, used by the imposter baker
and ``instlod preview``.

Importing this module sets ``PYOPENGL_PLATFORM=osmesa`` (unless it is already set) before OpenGL is
imported.  Every draw goes through one small shader of ours; :data:`MODE_ALBEDO` (unlit base colour,
sRGB bytes as in glTF), :data:`MODE_NORMAL` (object-space normal encoded ``n * 0.5 + 0.5``) and
:data:`MODE_LIT` (for previews).  Alpha: OPAQUE -> 1; MASK -> fragments below the cutoff are discarded;
BLEND -> alpha as is.  Pixels come out straight (not premultiplied) alpha.

The pyrender and OSMesa defects this module works around, and how, are in ``docs/imposters.md``
("The offscreen renderer").

Everything runs in the calling thread; OSMesa contexts are not thread-safe, so parallel baking must use
processes.  Always ``delete()`` a :class:`Renderer` (or use it as a context manager).
"""
from __future__ import annotations

import os
import re
import threading

if os.environ.get("PYOPENGL_PLATFORM") is None:
    os.environ["PYOPENGL_PLATFORM"] = "osmesa"

from contextlib import contextmanager  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from typing import Iterator, Sequence  # noqa: E402

import numpy as np  # noqa: E402
import pyrender  # noqa: E402
import pyrender.renderer  # noqa: E402
from OpenGL import GL  # noqa: E402
from pyrender.platforms import osmesa as _osmesa  # noqa: E402
from pyrender.shader_program import ShaderProgram, ShaderProgramCache  # noqa: E402

from instlod.bake.mesh import LevelData, MaterialData  # noqa: E402

#: Serialises renders within a process: the state patches below are process-global (and OSMesa is not
#: thread-safe anyway: bake in processes).
_RENDER_LOCK = threading.Lock()

MODE_ALBEDO = 0
MODE_NORMAL = 1
MODE_LIT = 2
_ALPHA_CODES = {"OPAQUE": 0, "MASK": 1, "BLEND": 2}


# ----------------------------------------------------------------------------------------------
# pyrender / OSMesa fixes
# ----------------------------------------------------------------------------------------------

def _enable_framebuffers() -> None:
    """Make pyrender use its multisampled RGBA framebuffer under OSMesa (idempotent)."""
    _osmesa.OSMesaPlatform.supports_framebuffers = lambda self: True


_enable_framebuffers()


def ortho_depth(depth: np.ndarray, znear: float, zfar: float) -> np.ndarray:
    """Distance along the view axis from pyrender's depth image of an orthographic camera.

    pyrender returns ``2 n f / (f + n - z_ndc (f - n))`` (its perspective formula) and 0 where nothing
    was drawn.  The true eye-space distance is ``n + f - n f / d`` for d > 0.  Returns float64, +inf
    where nothing was drawn.
    """
    d = np.asarray(depth, dtype=np.float64)
    out = np.full(d.shape, np.inf)
    hit = d > 0
    out[hit] = znear + zfar - znear * zfar / d[hit]
    return out


_VERT = """#version 330 core
layout(location = 0) in vec3 position;
#ifdef NORMAL_LOC
layout(location = NORMAL_LOC) in vec3 normal;
#endif
#ifdef TEXCOORD_0_LOC
layout(location = TEXCOORD_0_LOC) in vec2 texcoord_0;
#endif
layout(location = INST_M_LOC) in mat4 inst_m;
uniform mat4 M;
uniform mat4 V;
uniform mat4 P;
// centroid: a pixel the triangle only partly covers is shaded at a covered point, not at the
// pixel centre outside the triangle (extrapolated normals and UVs are wrong at silhouettes)
centroid out vec3 frag_position;
#ifdef NORMAL_LOC
centroid out vec3 frag_normal;
#endif
#ifdef TEXCOORD_0_LOC
centroid out vec2 uv_0;
#endif
void main()
{
    gl_Position = P * V * M * inst_m * vec4(position, 1.0);
    frag_position = vec3(M * inst_m * vec4(position, 1.0));
#ifdef NORMAL_LOC
    frag_normal = mat3(transpose(inverse(M * inst_m))) * normal;
#endif
#ifdef TEXCOORD_0_LOC
    uv_0 = texcoord_0;
#endif
}
"""

_FRAG = """#version 330 core
struct Material {
    vec3 emissive_factor;
    vec4 base_color_factor;
    float metallic_factor;
    float roughness_factor;
#ifdef HAS_BASE_COLOR_TEX
    sampler2D base_color_texture;
#endif
};
uniform Material material;
uniform vec3 cam_pos;
centroid in vec3 frag_position;
#ifdef NORMAL_LOC
centroid in vec3 frag_normal;
#endif
#ifdef TEXCOORD_0_LOC
centroid in vec2 uv_0;
#endif
out vec4 frag_color;
void main()
{
    vec4 c = material.base_color_factor;
#ifdef HAS_BASE_COLOR_TEX
#ifdef TEXCOORD_0_LOC
    // the texture is stored premultiplied (bake_base_color), so filtering never mixes in the colour
    // of transparent texels; un-premultiply after filtering
    vec4 t = texture(material.base_color_texture, uv_0);
    c = c * vec4(t.a > 0.0 ? t.rgb / t.a : vec3(0.0), t.a);
#endif
#endif
    int mode = int(material.emissive_factor.x + 0.5);
    int amode = int(material.emissive_factor.y + 0.5);
    float cutoff = material.emissive_factor.z;
    if (amode == 1) {
        if (c.a < cutoff) discard;
        c.a = 1.0;
    } else if (amode == 2) {
        if (c.a < 0.5 / 255.0) discard;
    } else {
        c.a = 1.0;
    }
#ifdef NORMAL_LOC
    vec3 n = normalize(frag_normal);
    if (!gl_FrontFacing) n = -n;
#else
    vec3 n = normalize(cross(dFdx(frag_position), dFdy(frag_position)));
#endif
    vec3 rgb;
    if (mode == 0) {
        rgb = c.rgb;
    } else if (mode == 1) {
        rgb = n * 0.5 + 0.5;
    } else {
        vec3 to_cam = normalize(cam_pos - frag_position);
        vec3 l = normalize(to_cam + vec3(0.0, 0.8, 0.0));
        rgb = c.rgb * (0.3 + 0.7 * max(dot(n, l), 0.0));
    }
    rgb = clamp(rgb, 0.0, 1.0);
    frag_color = vec4(rgb * c.a, c.a);
}
"""

_SOURCES = {"instlod.vert": _VERT, "instlod.frag": _FRAG}


class _StringShaderProgram(ShaderProgram):
    """A pyrender ShaderProgram whose sources are the strings above, not files."""

    def _load(self, shader_filename):
        text = _SOURCES[shader_filename]

        def ifdef(m):
            return "#if 1" if m.group(1) in self.defines else "#if 0"

        def ifndef(m):
            return "#if 0" if m.group(1) in self.defines else "#if 1"

        text = re.sub(r"#ifdef\s+([a-zA-Z_][a-zA-Z_0-9]*)\s*$", ifdef, text, flags=re.MULTILINE)
        text = re.sub(r"#ifndef\s+([a-zA-Z_][a-zA-Z_0-9]*)\s*$", ifndef, text, flags=re.MULTILINE)
        for name, value in self.defines.items():
            text = text.replace(name, str(value))
        return text


class _ShaderCache(ShaderProgramCache):
    """Replaces the renderer's program cache: every program is ours, whatever pyrender asks for.

    Keyed on the defines alone: one cache belongs to one renderer, hence one context.  (pyrender's
    own cache also keys on ``OpenGL.contextdata.getContext()``, which under OSMesa changes from one
    render to the next, so it recompiled every program on every render.)
    """

    def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
        defines = dict(defines or {})
        key = tuple(sorted(defines.items()))
        if key not in self._program_cache:
            self._program_cache[key] = _StringShaderProgram("instlod.vert", "instlod.frag", None, defines)
        return self._program_cache[key]


@contextmanager
def _premultiplied_blending(*, blend_writes_depth: bool) -> Iterator[None]:
    """Within the block, pyrender's BLEND state becomes premultiplied 'over' for colour AND alpha.

    Unless ``blend_writes_depth``, BLEND primitives also stop writing depth: they are drawn unsorted,
    and a far fragment drawn after a near one would otherwise fail the depth test and lose its alpha
    (alpha 'over' is order-independent; colour then is not, which is accepted).  Opaque and MASK
    surfaces are drawn first by pyrender and still hide what is behind them.
    """
    blend_func, clear = pyrender.renderer.glBlendFunc, pyrender.renderer.glClear

    def patched_blend_func(sfactor, dfactor):
        if sfactor == GL.GL_SRC_ALPHA and dfactor == GL.GL_ONE_MINUS_SRC_ALPHA:
            GL.glBlendFuncSeparate(GL.GL_ONE, GL.GL_ONE_MINUS_SRC_ALPHA, GL.GL_ONE, GL.GL_ONE_MINUS_SRC_ALPHA)
            GL.glDepthMask(GL.GL_TRUE if blend_writes_depth else GL.GL_FALSE)
        else:
            blend_func(sfactor, dfactor)
            GL.glDepthMask(GL.GL_TRUE)

    def patched_clear(mask):
        GL.glDepthMask(GL.GL_TRUE)  # a masked depth buffer would not be cleared
        clear(mask)

    pyrender.renderer.glBlendFunc, pyrender.renderer.glClear = patched_blend_func, patched_clear
    try:
        yield
    finally:
        pyrender.renderer.glBlendFunc, pyrender.renderer.glClear = blend_func, clear


@contextmanager
def _single_sample() -> Iterator[None]:
    """Within the block, pyrender's ``glEnable(GL_MULTISAMPLE)`` becomes a disable: every sample of
    a pixel then takes the pixel centre's coverage and depth (the resolved depth of a multisampled
    buffer is otherwise one sample's, a fraction of a pixel off the centre)."""
    original = pyrender.renderer.glEnable

    def enable(cap):
        if cap == GL.GL_MULTISAMPLE:
            GL.glDisable(GL.GL_MULTISAMPLE)
        else:
            original(cap)

    pyrender.renderer.glEnable = enable
    try:
        yield
    finally:
        pyrender.renderer.glEnable = original


# ----------------------------------------------------------------------------------------------
# Colour helpers
# ----------------------------------------------------------------------------------------------

def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1.0 / 2.4) - 0.055)


def bake_base_color(material: MaterialData, has_uvs: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """The pyrender base colour factor and texture that render ``material``'s base colour as sRGB bytes.

    glTF: base colour = factor (linear) x texture (sRGB-decoded); the result is stored sRGB-encoded.
    Returns (factor (4,) float32, texture (H, W, 4) uint8 or None).  With a texture, the linear factor
    is folded into a copy of it per texel (exact up to the 8-bit rounding) and the factor is 1; the
    copy is PREMULTIPLIED by its alpha (the shader divides after filtering), so bilinear filtering and
    mipmaps never bring in the colour of a cut-out texel (often black or white in real assets).  For
    OPAQUE materials the texture's alpha is set to 255 first (it means nothing there).  Without a
    texture (or without UVs) the factor's colour is sRGB-encoded.
    """
    f = np.clip(np.asarray(material.base_color_factor, dtype=np.float64), 0.0, 1.0)
    tex = material.texture if has_uvs else None
    if tex is None:
        rgb = linear_to_srgb(f[:3])
        return np.array([*rgb, f[3]], dtype=np.float32), None
    tex = np.asarray(tex)
    if tex.ndim != 3 or tex.shape[2] != 4 or tex.dtype != np.uint8:
        raise ValueError(f"material {material.name!r}: texture must be (H, W, 4) uint8, "
                         f"not {tex.shape} {tex.dtype}")
    out = np.array(tex, dtype=np.uint8, copy=True)
    if not np.all(f[:3] == 1.0):
        lut = np.round(linear_to_srgb(srgb_to_linear(np.arange(256) / 255.0)[None, :] * f[:3, None]) * 255.0)
        for k in range(3):
            out[..., k] = lut[k].astype(np.uint8)[tex[..., k]]
    if material.alpha_mode == "OPAQUE":
        out[..., 3] = 255
    elif f[3] != 1.0:
        out[..., 3] = np.round(tex[..., 3] * f[3]).astype(np.uint8)
    if (out[..., 3] < 255).any():
        a = out[..., 3:].astype(np.uint32)
        out[..., :3] = ((out[..., :3].astype(np.uint32) * a + 127) // 255).astype(np.uint8)
    return np.ones(4, np.float32), np.ascontiguousarray(out)


def unpremultiply(rgba: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 4) premultiplied uint8 -> (straight colour (H, W, 3) float64 in [0, 1], alpha (H, W) float64).

    Colour is 0 where alpha is 0.
    """
    a = rgba[..., 3].astype(np.float64) / 255.0
    c = rgba[..., :3].astype(np.float64) / 255.0
    straight = np.divide(c, a[..., None], out=np.zeros_like(c), where=a[..., None] > 0)
    return np.clip(straight, 0.0, 1.0), a


# ----------------------------------------------------------------------------------------------
# Scenes, cameras, the renderer
# ----------------------------------------------------------------------------------------------

@dataclass
class SceneData:
    """A pyrender scene of one level, positions rebased on ``origin`` (float64, object space).

    The scene's coordinates are ``object - origin``: cameras must be placed in that frame
    (:func:`camera_pose`).  ``materials`` are the pyrender materials whose ``emissiveFactor`` carries
    the shader mode (:meth:`set_mode`).
    """

    scene: "pyrender.Scene"
    origin: np.ndarray
    materials: list
    camera_node: "pyrender.Node"
    alpha_codes: list
    draw_order: list  # mesh nodes: OPAQUE and MASK groups first, then BLEND, each in group order

    def set_mode(self, mode: int) -> None:
        for m, (code, cutoff) in zip(self.materials, self.alpha_codes):
            m.emissiveFactor = np.array([float(mode), float(code), float(cutoff)], np.float32)


def build_scene(level: LevelData, materials: Sequence[MaterialData], *,
                origin: np.ndarray | None = None) -> SceneData:
    """Build a pyrender scene of ``level`` (one mesh node per material group).

    Parameters
    ----------
    level : the geometry; ``normals`` optional (the shader then uses geometric normals), ``uvs``
      optional (textures are then ignored).
    materials : indexed by ``level.groups``' material numbers.
    origin : (3,) float64 object-space point subtracted (in float64) from the positions before they
      become float32, so that far-off-origin objects keep their precision.  Default: the bbox centre.
    """
    pos = np.asarray(level.positions, dtype=np.float64)
    idx = np.asarray(level.indices)
    if pos.ndim != 2 or pos.shape[1] != 3 or idx.ndim != 2 or idx.shape[1] != 3:
        raise ValueError(f"level positions/indices must be (n, 3)/(m, 3), not {pos.shape}/{idx.shape}")
    if origin is None:
        origin = (pos.min(axis=0) + pos.max(axis=0)) / 2 if len(pos) else np.zeros(3)
    origin = np.asarray(origin, dtype=np.float64).reshape(3)
    local = (pos - origin).astype(np.float32)
    normals = None if level.normals is None else np.asarray(level.normals, np.float32)
    uvs = None if level.uvs is None else np.asarray(level.uvs, np.float32)
    groups = level.groups or [(0, 0, len(idx))]
    if not materials:
        materials = [MaterialData()]

    scene = pyrender.Scene(bg_color=np.zeros(4), ambient_light=np.zeros(3))
    py_materials, codes, solid_nodes, blend_nodes = [], [], [], []
    for mat_index, first, count in groups:
        if count == 0:
            continue
        if not 0 <= mat_index < len(materials):
            raise ValueError(f"group names material {mat_index}, level has {len(materials)} materials")
        m = materials[mat_index]
        if m.alpha_mode not in _ALPHA_CODES:
            raise ValueError(f"material {m.name!r}: alpha_mode must be OPAQUE, MASK or BLEND, "
                             f"not {m.alpha_mode!r}")
        factor, tex = bake_base_color(m, uvs is not None)
        texture = None if tex is None else pyrender.Texture(source=tex, source_channels="RGBA")
        pm = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=factor, baseColorTexture=texture, metallicFactor=0.0, roughnessFactor=1.0,
            alphaMode=m.alpha_mode, alphaCutoff=float(np.clip(m.alpha_cutoff, 0.0, 1.0)),
            doubleSided=True)  # the runtime's rays meet both sides of every triangle (Embree culls none)
        # One primitive per group, with the vertices it uses, so groups draw in their own state.
        tri = idx[first:first + count]
        used, inverse = np.unique(tri.reshape(-1), return_inverse=True)
        prim = pyrender.Primitive(
            positions=local[used],
            normals=None if normals is None else normals[used],
            texcoord_0=None if (uvs is None or tex is None) else uvs[used],
            indices=inverse.reshape(-1, 3).astype(np.uint32), material=pm, mode=pyrender.GLTF.TRIANGLES)
        node = scene.add(pyrender.Mesh([prim]))
        (blend_nodes if m.alpha_mode == "BLEND" else solid_nodes).append(node)
        py_materials.append(pm)
        codes.append((_ALPHA_CODES[m.alpha_mode], float(np.clip(m.alpha_cutoff, 0.0, 1.0))))
    cam = pyrender.OrthographicCamera(xmag=1.0, ymag=1.0, znear=0.1, zfar=10.0)
    cam_node = scene.add(cam, pose=np.eye(4))
    data = SceneData(scene, origin, py_materials, cam_node, codes, solid_nodes + blend_nodes)
    data.set_mode(MODE_ALBEDO)
    return data


def camera_pose(view: np.ndarray, distance: float, *, up: np.ndarray = np.array([0.0, 1.0, 0.0]),
                target: np.ndarray = np.zeros(3)) -> np.ndarray:
    """(4, 4) float64 camera-to-scene pose of a camera at ``target + distance * view`` looking at
    ``target``: columns right r = normalize(cross(f, up)), up u = cross(r, f), and -f, with f = -view.

    This is exactly the imposter's view basis (docs/imposters.md).  ``view`` must not be parallel
    to ``up``.
    """
    v = np.asarray(view, dtype=np.float64)
    v = v / np.linalg.norm(v)
    f = -v
    r = np.cross(f, up)
    n = np.linalg.norm(r)
    if n < 1e-12:
        raise ValueError(f"view {view!r} is parallel to the up axis")
    r = r / n
    u = np.cross(r, f)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = r, u, v
    pose[:3, 3] = np.asarray(target, dtype=np.float64) + distance * v
    return pose


class Renderer:
    """An OSMesa offscreen renderer of ``width`` x ``height`` pixels (4x MSAA, RGBA) with our shader.

    Use as a context manager, or call :meth:`delete`; one per thread at most, baking uses processes.
    """

    def __init__(self, width: int, height: int):
        if os.environ.get("PYOPENGL_PLATFORM") != "osmesa":
            raise RuntimeError(f"instlod renders with OSMesa; PYOPENGL_PLATFORM is "
                               f"{os.environ.get('PYOPENGL_PLATFORM')!r}")
        self.width, self.height = int(width), int(height)
        self._r = pyrender.OffscreenRenderer(self.width, self.height)
        self._r._renderer._program_cache = _ShaderCache()
        self._order: list | None = None
        # pyrender draws scene.mesh_nodes (a set: hash order, varies between processes) sorted by node
        # distance (all equal here) and takes a BLEND material with opaque factor and texture for
        # solid; draw in SceneData.draw_order instead, for correct and deterministic blending.
        self._r._renderer._sorted_mesh_nodes = lambda scene: list(self._order)

    def render_ortho(self, data: SceneData, pose: np.ndarray, *, half_width: float, half_height: float,
                     znear: float, zfar: float, mode: int, multisample: bool = True
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Render through an orthographic camera at ``pose`` (scene frame, see :class:`SceneData`).

        Returns (premultiplied RGBA (H, W, 4) uint8, row 0 = top; eye-space distance from the camera
        (H, W) float64, +inf where nothing was drawn).  Pixel (row j, column i) is centred on the
        camera-plane point (x, y) = (2 (i + 0.5) / W - 1, 1 - 2 (j + 0.5) / H) x (half_width, half_height).

        With ``multisample`` (default) colour is 4x MSAA-resolved, BLEND surfaces write no depth, and
        the depth is that of ONE sample, up to 0.4 pixel off the pixel centre.  ``multisample=False``
        gives the depth at the pixel centre of the nearest surface not discarded, BLEND included (and
        aliased colour).
        """
        cam = data.camera_node.camera
        cam.xmag, cam.ymag, cam.znear, cam.zfar = float(half_width), float(half_height), float(znear), float(zfar)
        data.scene.set_pose(data.camera_node, pose)
        data.set_mode(mode)
        self._order = data.draw_order
        flags = pyrender.RenderFlags.FLAT | pyrender.RenderFlags.RGBA
        with _RENDER_LOCK, _premultiplied_blending(blend_writes_depth=not multisample):
            if multisample:
                color, depth = self._r.render(data.scene, flags=flags)
            else:
                with _single_sample():
                    color, depth = self._r.render(data.scene, flags=flags)
        return np.ascontiguousarray(color), ortho_depth(depth, znear, zfar)

    def delete(self) -> None:
        if self._r is not None:
            self._r.delete()
            self._r = None

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.delete()
