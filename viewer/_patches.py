"""Per-instance adjustments of pyrender 0.1.45's renderer: MSAA samples, colour-only read-back and
a lean lit shader.

pyrender 0.1.45 always renders into a 4x multisampled framebuffer and reads back colour *and* depth
(converting depth to metric units on the CPU). On a software rasteriser (Mesa llvmpipe) the
multisampling is the largest cost of a frame, and the depth read-back is wasted work for images.
:func:`install` replaces those two steps on one ``pyrender.Renderer`` instance (not the class):
a chosen number of MSAA samples per frame (0 = none: render straight into the read-back buffer)
and colour-only read-back. :func:`use_lean_shader` makes the lit pass use ``viewer/shaders/viewer_mesh.*``
(Lambert + Blinn-Phong for directional lights; pyrender's metallic-roughness shader, with a 4x4
inverse per vertex, is several times slower on llvmpipe). Everything else of pyrender is untouched.
"""
from __future__ import annotations

import numpy as np

from pathlib import Path

__all__ = ["install", "use_lean_shader", "SHADER_DIR"]

SHADER_DIR = Path(__file__).resolve().parent / "shaders"


def use_lean_shader(renderer) -> bool:
    """Serve ``mesh.vert``/``mesh.frag`` from :data:`SHADER_DIR` to ``renderer``; False if absent."""
    vert, frag = SHADER_DIR / "viewer_mesh.vert", SHADER_DIR / "viewer_mesh.frag"
    if not (vert.is_file() and frag.is_file()):
        return False
    from pyrender.shader_program import ShaderProgramCache

    class _LeanShaders(ShaderProgramCache):
        def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
            if vertex_shader == "mesh.vert" and fragment_shader == "mesh.frag" and geometry_shader is None:
                vertex_shader, fragment_shader = str(vert), str(frag)  # absolute: join keeps them
            return super().get_program(vertex_shader, fragment_shader, geometry_shader, defines)

    renderer._program_cache = _LeanShaders()
    return True


def install(renderer, samples: int) -> None:
    """Patch ``renderer`` (a ``pyrender.Renderer``): MSAA with ``renderer._viewer_samples`` samples
    (set before each render; 0 = none), colour-only read-back.

    One single-sample buffer is read back; a multisampled buffer per sample count is made on first
    use and kept until the viewport size changes.
    """
    from OpenGL import GL as gl

    renderer._viewer_samples = int(samples)
    state = {"dims": None, "resolve": None, "ms": {}}  # resolve / ms[n]: (framebuffer, colour rb, depth rb)

    def _make(w, h, n):
        rbs = gl.glGenRenderbuffers(2)
        for rb, fmt in zip(rbs, (gl.GL_RGBA8, gl.GL_DEPTH_COMPONENT24)):
            gl.glBindRenderbuffer(gl.GL_RENDERBUFFER, rb)
            if n > 0:
                gl.glRenderbufferStorageMultisample(gl.GL_RENDERBUFFER, n, fmt, w, h)
            else:
                gl.glRenderbufferStorage(gl.GL_RENDERBUFFER, fmt, w, h)
        fb = gl.glGenFramebuffers(1)
        gl.glBindFramebuffer(gl.GL_DRAW_FRAMEBUFFER, fb)
        gl.glFramebufferRenderbuffer(gl.GL_DRAW_FRAMEBUFFER, gl.GL_COLOR_ATTACHMENT0, gl.GL_RENDERBUFFER, rbs[0])
        gl.glFramebufferRenderbuffer(gl.GL_DRAW_FRAMEBUFFER, gl.GL_DEPTH_ATTACHMENT, gl.GL_RENDERBUFFER, rbs[1])
        return fb, rbs[0], rbs[1]

    def _free(t):
        fb, cb, db = t
        gl.glDeleteFramebuffers(1, [fb])
        gl.glDeleteRenderbuffers(2, [cb, db])

    def delete_main_framebuffer():
        if state["resolve"] is not None:
            _free(state["resolve"])
        for t in state["ms"].values():
            _free(t)
        state.update(dims=None, resolve=None, ms={})
        r = renderer
        r._main_fb = r._main_fb_ms = r._main_cb = r._main_cb_ms = r._main_db = r._main_db_ms = None
        r._main_fb_dims = (None, None)

    def configure_main_framebuffer():
        r = renderer
        dims = (r.viewport_width, r.viewport_height)
        if state["dims"] != dims:
            delete_main_framebuffer()
            state["resolve"] = _make(*dims, 0)
            state["dims"] = dims
        n = int(r._viewer_samples)
        if n > 0 and n not in state["ms"]:
            state["ms"][n] = _make(*dims, n)
        r._main_fb, r._main_cb, r._main_db = state["resolve"]
        r._main_fb_ms = state["ms"][n][0] if n > 0 else r._main_fb
        r._main_fb_dims = dims

    def read_main_framebuffer(scene, flags):
        r = renderer
        w, h = r._main_fb_dims
        if r._main_fb_ms != r._main_fb:  # resolve the multisampled colour buffer
            gl.glBindFramebuffer(gl.GL_READ_FRAMEBUFFER, r._main_fb_ms)
            gl.glBindFramebuffer(gl.GL_DRAW_FRAMEBUFFER, r._main_fb)
            gl.glBlitFramebuffer(0, 0, w, h, 0, 0, w, h, gl.GL_COLOR_BUFFER_BIT, gl.GL_NEAREST)
        gl.glBindFramebuffer(gl.GL_READ_FRAMEBUFFER, r._main_fb)
        gl.glPixelStorei(gl.GL_PACK_ALIGNMENT, 1)
        buf = gl.glReadPixels(0, 0, w, h, gl.GL_RGB, gl.GL_UNSIGNED_BYTE)
        color = np.frombuffer(buf, dtype=np.uint8).reshape(h, w, 3)[::-1]  # GL rows start at the bottom
        return color, None

    renderer._configure_main_framebuffer = configure_main_framebuffer
    renderer._delete_main_framebuffer = delete_main_framebuffer
    renderer._read_main_framebuffer = read_main_framebuffer
