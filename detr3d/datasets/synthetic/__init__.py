"""An embedded procedural nuScenes: six ray-cast camera views of boxes in the real n015 camera rig.

Why: the project must train and be tested without downloading nuScenes, yet the model must not be able to
tell this dataset from the nuScenes loader. So every sample uses the nuScenes conventions exactly (LIDAR_TOP
frame boxes, 2 Hz keyframes, real calibration, global ego poses, the 10 classes with their sizes, speeds and
attributes) and the images are exact renderings of those boxes: every pixel of each camera is ray-cast
against the oriented boxes (slab test, nearest hit wins), a textured ground plane and a sky.

A scene is ``samples_per_scene`` keyframes 0.5 s apart. The ego drives along an arc in the global frame;
objects move with constant global velocity (static ones have exactly 0), so ``gt`` velocity = displacement
/ 0.5 s between consecutive samples. Velocities are global velocities rotated into the lidar frame (the
mmdet3d convention: not ego-motion compensated). The ground is the ego z = 0 plane (about z = -1.84 m in the
lidar frame, tilted by the lidar's 1.4 degree mounting); boxes stand upright on it and their lidar-frame
yaw is the heading's azimuth, as in the mmdet3d infos.

Appearance a small CNN can learn: a class colour and class texture (window bands, stripes, checker, dots,
cone bands ...), a light front face and a dark red back face (heading is visible), a darker top, Lambert
shading from a per-scene sun, fog, clutter that is not an object (poles, blobs, distant buildings), mild
ground texture, per-camera exposure jitter and pixel noise. Nothing is read from disk except the rig JSON:
the scene of a sample is regenerated from (seed, split, scene index) and the sample's noise from (seed,
split, index), so a given index is bit-identical on every call and in every worker (which is what lets
`cache` keep renders in memory, up to a bound, without changing a sample).

Cost (measured, one core of the 2-core dev machine, default scale 0.14): about 30 ms per sample (scene
5 ms, ray casting 5 ms, shading 15 ms, noise and normalisation 5 ms); ``annotations`` alone about 5 ms.
Statistics of the default train split (700 samples): 10-30 boxes per sample (mean 19); classes car 32%,
pedestrian 19%, barrier 13%, traffic_cone 12%, truck 9%, trailer 4%, bus 3%, motorcycle 3%,
construction_vehicle 3%, bicycle 2%; 16% of the centres beyond 45 m; about 10% of the boxes have no
visible pixel (``num_pts`` 0) and about 25% are seen by two cameras.

Layout: `scene` generates the procedural scene (global frame) and its boxes at a keyframe, `render` casts
and shades the camera pixels, `cache` keeps rendered samples, `dataset` holds `SyntheticNuScenes`. The nuScenes-schema export of these
scenes is `detr3d.datasets.export.export_nuscenes`.
"""

from detr3d.datasets.synthetic.dataset import DEFAULT_NUM_SAMPLES, PC_RANGE, SPLITS, SyntheticNuScenes

__all__ = [
    "DEFAULT_NUM_SAMPLES",
    "PC_RANGE",
    "SPLITS",
    "SyntheticNuScenes",
]
