"""AutoCastSim recordings (the paper's real data) into the frame data contract.

Modules: ``config`` (settings, validation, ``AutocastError``), ``carla`` (CARLA's left-handed
conventions and the LiDAR preprocessing), ``layout`` (files and episodes), ``frames`` (one
frame into the contract), ``converter`` (the resumable conversion); this package re-exports them.

Reads the layout that AutoCastSim's data logger writes and Coopernaut reads
(docs/autocast.md)::

    <root>/{Train,Val}/<trace_id>/episode_<trace_id:05d>/
        measurements/<frame>.json   <actorId>_LIDAR/<frame>.npy   <actorId>_RGB/<frame>.png  ...

and converts it, resumably, into the memmap dataset format of
``a2maml.data.storage`` (``python -m trainers.convert_autocast``), so that
``python -m trainers.train data=autocast data.path=<out>`` runs every method on it.

Frames
    indexed by their CARLA frame ids (``int(stem)`` of ``measurements/*.json``,
    sorted); ``frame_id`` keeps the CARLA id, ``trail_id`` the trace id.
Agents
    slot 0 is the ego (``ego_vehicle_id``); slots 1.. are up to
    ``max_collaborators`` *connected* vehicles (an actor with at least one
    ``<actorId>_<sensor>`` folder in the episode) of ``other_actors`` within
    ``comm_range`` metres of the ego, nearest first (ties: smaller actor id).
Frames of reference
    CARLA is left-handed (x forward, y right, z up, yaw clockwise seen from
    above, degrees). The contract is right-handed (x forward, y left, z up,
    yaw counter-clockwise, radians): a CARLA vector (x, y, z) is (x, -y, z)
    here and a CARLA yaw is its negative. Poses are
    ``inverse(ego transform with z = 0) @ other transform`` (CARLA's world
    matrices) read in the ego's frame and mirrored in y.
LiDAR
    Coopernaut's preprocessing (every step configurable, ``LidarPrepConfig``):
    undo the logger's z negation, add the roof mount height
    ``2 * extent_z + roof_margin`` (z becomes height above the vehicle's origin
    on the ground), rotate by the car alignment, crop and voxelise in that
    aligned frame, keep unique voxels, subsample or pad to ``npoints``; then
    map the aligned frame back into the contract frame (the vehicle frame
    mirrored in y). Padding is *masked* (``mask`` False) by default instead of
    Coopernaut's duplicated points (``pad: repeat`` restores those).
    Random choices use a generator seeded by (seed, split, trace, frame, actor),
    so a frame converts identically in any order, run or resumption.
Bad input
    ``AutocastError`` names the file and what was expected; per frame, it is a
    counted skip (``on_error: skip``) or stops the run (``on_error: raise``).
"""
from __future__ import annotations

from .config import AutocastConfig, AutocastError, FORMAT_NOTE, LidarPrepConfig, SCENARIO_IDS, SKIP_REASONS, as_config, content_config, validate_config
from .carla import MIRROR_Y, carla_matrix, contract_pose, preprocess_lidar, relative_matrix
from .layout import Episode, check_root, open_episode, read_lidar_file, read_measurement, read_rgb_file, scan_split
from .frames import Agent, convert_frame, empty_frame, frames_to_td, select_agents
from .converter import Converter, EpisodeReport, convert, read_episode, skip_summary

__all__ = ["Agent", "AutocastConfig", "AutocastError", "Converter", "Episode", "EpisodeReport", "FORMAT_NOTE", "LidarPrepConfig", "MIRROR_Y", "SCENARIO_IDS", "SKIP_REASONS", "as_config", "carla_matrix", "check_root", "content_config", "contract_pose", "convert", "convert_frame", "empty_frame", "frames_to_td", "open_episode", "preprocess_lidar", "read_episode", "read_lidar_file", "read_measurement", "read_rgb_file", "relative_matrix", "scan_split", "select_agents", "skip_summary", "validate_config"]
