"""Deterministic synthetic RGB-D sequences with ground truth, for tests and demos.

A scene of procedurally textured rectangles (``scene``, ``textures``) is ray cast
(``render``) along a walk of several laps (``trajectory``) and written in the TUM RGB-D
layout (``generate``). World axes: metres, z up (gravity -z), floor at z = 0.
"""

from cloudvslam.synth.generate import (
    SynthSettings,
    SynthSummary,
    generate_frames,
    make_scene,
    make_trajectory,
    read_synth_info,
    read_synth_settings,
    synthesize,
)
from cloudvslam.synth.render import render
from cloudvslam.synth.rig import distort_image, synthesize_rig_sequence
from cloudvslam.synth.scene import SCENE_BUILDERS, Rectangle, Scene

__all__ = [
    "SCENE_BUILDERS",
    "Rectangle",
    "Scene",
    "SynthSettings",
    "SynthSummary",
    "distort_image",
    "generate_frames",
    "make_scene",
    "make_trajectory",
    "read_synth_info",
    "read_synth_settings",
    "render",
    "synthesize",
    "synthesize_rig_sequence",
]
