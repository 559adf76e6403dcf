"""Camera image renderer: runway scenes as the sensor sees them, with exact truth.

``Renderer(camera, runway, options, seed).render(R_CtoR, p_CinR_m, ...)`` gives a
:class:`RenderedFrame` (uint8 BGR image + :class:`datasets.records.FrameTruth`);
``Renderer.hook()`` plugs it into ``datasets.simulator.simulate(image_hook=...)``.
See ``docs/render.md``.
"""
from datasets.render.options import (
    ImageEncoding,
    RenderOptions,
    RenderOptionsError,
    RenderPreset,
    Season,
)
from datasets.render.renderer import (
    RenderedFrame,
    Renderer,
    RenderHook,
    camera_pose_on_approach,
    motion_kernel,
    runway_free_poses,
    scattered_approach_poses,
)

__all__ = [
    "ImageEncoding", "RenderOptions", "RenderOptionsError", "RenderPreset", "Season",
    "RenderedFrame", "Renderer", "RenderHook", "camera_pose_on_approach", "motion_kernel",
    "runway_free_poses", "scattered_approach_poses",
]
