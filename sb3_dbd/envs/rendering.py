"""Fast offscreen rendering of a MuJoCo scene and the exact agent mask from its segmentation render.

One :class:`SceneRenderer` keeps a ``mujoco.Renderer`` (and its GL context) alive for the life of the environment,
updates the scene once per frame and renders it twice: colour, then segmentation. With the default ``fast=True``
the colour pass skips what costs most on a CPU rasteriser (shadow maps, floor reflections, 4x multisampling); the
segmentation pass is never anti-aliased, so without multisampling both passes cover exactly the same pixels and the
mask is exact.

Which objects count as the agent (:class:`AgentMask`): every geom, site and tendon attached to a moving body
(not the world body), plus a few world-body objects that carry task information, listed in
:data:`TASK_WORLD_OBJECTS` (reacher's target and arm base, finger's target). Everything else (skybox, floor, walls,
cartpole's rails) is background.
"""

from __future__ import annotations

import mujoco
import numpy as np

_WORLD_BODY = 0

# Objects on the world body that belong to the foreground: {domain: {object type: names}}.
TASK_WORLD_OBJECTS: dict[str, dict[str, tuple[str, ...]]] = {
    "reacher": {"geom": ("target", "root")},  # the goal and the arm's base
    "finger": {"site": ("target",)},  # the goal of the turn tasks (hidden in spin)
}

_OBJ_TYPES = {
    "geom": int(mujoco.mjtObj.mjOBJ_GEOM),
    "site": int(mujoco.mjtObj.mjOBJ_SITE),
    "tendon": int(mujoco.mjtObj.mjOBJ_TENDON),
}

# Effects turned off by ``fast=True``: they change shading, not which pixels an object covers.
_FAST_OFF_FLAGS = (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION)


def _gl_error_message(error: Exception) -> str:
    backend = getattr(mujoco.GLContext, "__module__", "?").rpartition(".")[2]
    return (
        f"MuJoCo could not create an OpenGL context with its {backend!r} backend ({error}). MuJoCo picks the backend "
        "from MUJOCO_GL when it is first imported; sb3_dbd sets MUJOCO_GL=egl only if mujoco, dm_control or shimmy "
        "were not imported before it. Set MUJOCO_GL=egl (or osmesa) in the environment, or import sb3_dbd first."
    )


class AgentMask:
    """
    Turns a segmentation render into a boolean agent mask.

    :param model: the MuJoCo model
    :param domain: dm_control domain name, to add its task objects from :data:`TASK_WORLD_OBJECTS`
    """

    def __init__(self, model: mujoco.MjModel, domain: str) -> None:
        keep = {
            "geom": model.geom_bodyid != _WORLD_BODY,
            "site": model.site_bodyid != _WORLD_BODY,
            "tendon": np.ones(model.ntendon, dtype=bool),
        }
        for kind, names in TASK_WORLD_OBJECTS.get(domain, {}).items():
            for name in names:
                index = mujoco.mj_name2id(model, _OBJ_TYPES[kind], name)
                if index >= 0:
                    keep[kind][index] = True
        # One flat lookup table indexed by start[object type] + object id, whose last entry means "background".
        self._start = np.full(max(_OBJ_TYPES.values()) + 1, -1, dtype=np.int64)
        position = 0
        for kind, obj_type in _OBJ_TYPES.items():
            self._start[obj_type] = position
            position += len(keep[kind])
        self._table = np.concatenate([*(keep[kind] for kind in _OBJ_TYPES), [False]])
        self._background = position
        self.names = {
            kind: tuple(mujoco.mj_id2name(model, _OBJ_TYPES[kind], int(i)) or f"{kind}{i}" for i in np.flatnonzero(keep[kind]))
            for kind in _OBJ_TYPES
        }

    def __call__(self, segmentation: np.ndarray) -> np.ndarray:
        """
        :param segmentation: ``(H, W, 2)`` int32 render of (object id, object type), ``-1`` for background
        :return: ``(H, W)`` bool mask, ``True`` on agent pixels
        """
        object_id, object_type = segmentation[..., 0], segmentation[..., 1]
        known = (object_type >= 0) & (object_type < len(self._start))
        start = np.where(known, self._start[np.where(known, object_type, 0)], -1)
        index = np.where(start >= 0, start + object_id, self._background)
        return self._table[index]


class SceneRenderer:
    """
    Renders one camera of a MuJoCo model at a fixed size, in colour and as a segmentation map.

    :param model: the MuJoCo model (its offscreen buffer is enlarged if needed)
    :param height: image height in pixels
    :param width: image width in pixels
    :param camera_id: index of the model camera to render from
    :param skybox: draw the skybox (no need when the background is replaced anyway)
    :param fast: turn off shadows, reflections and multisampling (several times faster on CPU rendering);
        ``False`` keeps dm_control's default look
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        *,
        height: int,
        width: int,
        camera_id: int = 0,
        skybox: bool = True,
        fast: bool = True,
    ) -> None:
        if not -1 <= camera_id < model.ncam:
            raise ValueError(
                f"camera_id={camera_id} is out of range: this model has {model.ncam} cameras (ids 0..{model.ncam - 1})"
            )
        self.height, self.width, self.camera_id = height, width, camera_id
        visual = model.vis
        visual.global_.offwidth = max(visual.global_.offwidth, width)
        visual.global_.offheight = max(visual.global_.offheight, height)
        samples = visual.quality.offsamples
        if fast:
            visual.quality.offsamples = 0  # read once, when the GL framebuffer is created
        try:
            self._renderer = mujoco.Renderer(model, height, width, max_geom=max(1000, 4 * model.ngeom))
        except mujoco.FatalError as error:
            raise RuntimeError(_gl_error_message(error)) from error
        finally:
            visual.quality.offsamples = samples
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = skybox
        if fast:
            for flag in _FAST_OFF_FLAGS:
                flags[flag] = False

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """
        :param data: the simulation state to draw
        :return: ``(height, width, 3)`` uint8 RGB image
        """
        self._renderer.update_scene(data, camera=self.camera_id)
        return self._renderer.render()

    def render_with_segmentation(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """
        Render colour and segmentation of the same scene (updated once).

        :param data: the simulation state to draw
        :return: ``(height, width, 3)`` uint8 RGB image and ``(height, width, 2)`` int32 (object id, object type)
        """
        rgb = self.render(data)
        self._renderer.enable_segmentation_rendering()
        try:
            segmentation = self._renderer.render()
        finally:
            self._renderer.disable_segmentation_rendering()
        return rgb, segmentation

    def close(self) -> None:
        """Free the GL context (safe to call twice)."""
        renderer, self._renderer = getattr(self, "_renderer", None), None
        if renderer is not None:
            renderer.close()
