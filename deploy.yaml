# The deployment that `dinoreg-edge run deploy.yaml` runs. Relative paths are relative to this file.
#
# bundle: an exported bundle folder; models/default-int8 is the trained default, INT8-quantized
# (models/README.md); models/default-fp32 is the same model in float.
# "untrained:<preset>" exports a fixed-seed RANDOM-WEIGHT bundle once into the cache folder (README "Privacy")
# (needs the PyTorch extras; for pipeline tests only - its registrations are not meaningful).
bundle: models/default-int8

source:
  type: synthetic            # synthetic | 3dmatch | tum | kitti | redwood | oak | realsense | serial_lidar
  # path: ../shared/data/redkitchen   # replay folder for 3dmatch / tum / kitti / redwood
  options:                   # passed to the source (see devices/)
    num_frames: 300
    seed: 0
    width: 320
    height: 240

# calibration: camera.yaml  # optional: ROS / OpenCV / Kalibr / KITTI / 3DMatch file overriding the source's

runtime:
  threads: 2                 # CPU budget (ONNX Runtime intra-op threads)
  latency_budget_ms: 88      # per frame; frames over it are counted in the summary (the measured stream
                             # p90 with tracking, docs/latency.md)
  max_points: 30000
  keep_latest_only: auto     # auto: drop stale frames for live / real-time sources
  refine: icp                # after LGR: icp (kept only when the learned matches verify it) | off
  acceptance: bundle         # bundle: frames the bundle's calibrated rule does not trust come back
                             # failed and do not move the trajectory (docs/acceptance.md) | off
  tracking: icp              # icp: verify each frame's predicted motion by ICP and run the model only
                             # when that fails (docs/latency.md) | off: the model on every frame
  model_scale: auto          # the network's unit of length: auto (coarser for room-scale frames, chosen
                             # per pair from the depth; docs/accuracy.md) | a number >= 1 | 1: metres
  fallback: classical        # when the learned estimate is refused: classical (FPFH + RANSAC on the dense
                             # clouds, judged by the pose verifier; docs/accuracy.md) | off

keyframe:
  min_inliers: 30            # below this against the keyframe, the frame becomes the new keyframe
  min_confidence: 0.05       # inlier ratio
  max_interval: 30           # frames
  min_tracked_overlap: 0.7   # a tracked frame sharing less of its points with the keyframe -> new keyframe

# A run never replaces an earlier one: `run` refuses a non-empty outputs.dir (or --out) unless
# `run --overwrite`, and touches nothing there before the source has opened.
outputs:
  dir: out/run               # trajectory.txt (TUM), frames.jsonl, summary.json (three different files)
  record: false              # also record the stream as a 3DMatch scan folder (dir/recording)
