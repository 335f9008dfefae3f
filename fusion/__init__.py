"""rhinous.fusion: combines every stream into world-frame products, and owns the ``rhinous`` command line.

Modules
-------
timebase    clock offset/drift fits, latency by cross-correlating a shared motion, stream
            tracks interpolated at query times (SE(2), linear, unwrapped angle), gaps refused
frames      the frame chain world -> base -> winch exit -> cable -> rotation unit -> sensor ->
            elements, from TOML, with covariance propagated to every world point
estimation  filterpy Kalman filtering + RTS smoothing of the base pose (VO + wheel odometry)
            and of the winch depth (roller encoder, drum cross-check)
leak        leak map: world-frame along-beam components, gridded flow, outlet localisation by
            a robust sink-model fit with its ellipsoid and a "no outlet" test; PNG / VTK / HDF5
debris      debris map: voxel compounding of TFM images, hole filling, isosurface, accuracy
            and completeness against a truth surface; VTK / PNG / HDF5
alignment   every stream on the host clock; the rig's state (pose, depth, angle) at any time
stages      the typed records the processing stages pass (UVPLine, TFMImage, LeakMap, Refusal, ...)
pipeline    processing of any recording into the products (``rhinous process``)
sim         the simulated tank survey (robot, winch, lattice pass, acquisition into a recording)
cli         every ``rhinous`` command, one module each (``register`` + ``run``); the entry point

Every stage is a function of arrays and records, so a campaign of recordings can be mapped
over a cluster unchanged. fusion may import every other package; none imports it.
"""

from .debris import DebrisMap, VoxelGrid, compound, debris_map
from .estimation import filter_depth, fuse_base_pose
from .frames import FrameChain, load_frame_chain
from .leak import LeakData, SinkFit, fit_sink, grid_flow, leak_data
from .pipeline import process_run, read_recording
from .sim.survey import load_survey, run_survey
from .timebase import Timebase, Track, estimate_latency, fit_clock

__all__ = ["Timebase", "Track", "fit_clock", "estimate_latency", "FrameChain", "load_frame_chain",
           "fuse_base_pose", "filter_depth", "LeakData", "leak_data", "fit_sink", "SinkFit", "grid_flow",
           "VoxelGrid", "compound", "debris_map", "DebrisMap", "load_survey", "run_survey",
           "read_recording", "process_run"]
