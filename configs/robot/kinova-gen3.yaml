# Kinova Gen3 (7 DoF) with the Robotiq 2F-85, driven through the Kortex API (Kinova's kortex_api wheel, see
# docs/robot-client.md). Base frame: the arm's base (x forward, y left, z up); poses are the tool frame Kortex reports.
# Load with RobotConfig.from_yaml; the adapter block is KinovaSettings (oasis_client/robots/kinova.py).
robot: kinova
control_hz: 20.0
cameras:
  # Third-person camera: REPLACE the extrinsic with your calibration (base_from_camera, OpenCV camera axes:
  # x right, y down, z forward). The policy's trajectory is predicted in this camera's frame.
  - name: cam_high
    width: 224
    height: 224
    intrinsics: [[200.0, 0.0, 112.0], [0.0, 200.0, 112.0], [0.0, 0.0, 1.0]]
    extrinsic:
      - [0.0, -0.755689, 0.654931, -0.15]
      - [-1.0, 0.0, 0.0, 0.0]
      - [0.0, -0.654931, -0.755689, 0.75]
      - [0.0, 0.0, 0.0, 1.0]
    device: 0
    # Reopen the device when it stops delivering (the arm holds meanwhile). Only with a stable device path
    # (/dev/v4l/by-id/...): a replugged camera may come back under another index, as another camera's input.
    reconnect: false
  # The Gen3's wrist camera (or any camera on the hand): it moves with the tool, so no fixed extrinsic.
  - name: cam_wrist
    width: 224
    height: 224
    intrinsics: [[160.0, 0.0, 112.0], [0.0, 160.0, 112.0], [0.0, 0.0, 1.0]]
    device: 1
    reconnect: false
safety:
  max_step_translation_m: 0.02  # 0.4 m/s at 20 Hz; the adapter's max_speed_m_s is the tighter limit
  max_step_rotation_rad: 0.15
  # A tabletop box well inside the Gen3's 0.90 m reach, containing Home (0.457, 0.001, 0.434); the adapter
  # clamps every target into it. Raise workspace_min z above your table surface.
  workspace_min: [0.20, -0.40, 0.03]
  workspace_max: [0.75, 0.40, 0.70]
  gripper_debounce_ticks: 3
  watchdog_s: 0.5
  # A camera frame older than this holds the arm and is never sent: two periods of a 30 fps camera, plus jitter.
  max_frame_age_s: 0.1
# Where the operator's `h` (go home) moves the arm, slowly and through the safety clamp: [x, y, z, rx, ry, rz], base
# frame, inside the safety workspace. Without it, `h` is refused with a warning.
# Kortex's Home puts the tool near (0.457, 0.001, 0.434) m: measure the pose this config reports there before you
# set it.
# home: [x, y, z, rx, ry, rz]
# The consistency monitor (docs/robot-client.md, "Consistency monitor"): when the policy's trajectory and action heads
# disagree (the mean of the chunks' position_mean_m over the last `window` chunks), commands take slow_factor of
# the clamp's step past slow_above and the arm holds past hold_above, or while a chunk jumps from the previous one by
# more than jump_above. `calibrated`: the checkpoint's thresholds, from the server's hello; a checkpoint without them
# leaves the monitor off (without jump_above, the jump check), with a warning. Delete the block to turn it off.
monitor:
  slow_above: calibrated  # metres, or calibrated
  hold_above: calibrated
  window: 5  # chunks
  slow_factor: 0.5
  jump_above: calibrated  # a chunk this far (metres) from the previous one holds the arm; delete: no jump check
adapter:
  host: 192.168.1.10  # Kinova's factory address
  port: 10000
  username: admin  # factory credentials: change them on the arm and here
  password: admin
  session_inactivity_timeout_ms: 60000
  connection_inactivity_timeout_ms: 2000
  gain: 0.8  # fraction of the pose error closed per control tick (1.0 = dead-beat, overshoots with RPC latency)
  max_speed_m_s: 0.1
  max_rotation_speed_deg_s: 30.0
  watchdog_s: 0.1  # stop the persisting twist when no target arrives for this long (2 ticks at 20 Hz)
  gripper: true
  clear_faults: false  # true: clear faults found at connect instead of refusing to start
