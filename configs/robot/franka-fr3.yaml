# Franka Research 3 with the Franka Hand, driven through franky (pip install 'oasis-client[franka]').
# Base frame: the robot's base (x forward, y to the robot's left, z up). Load with RobotConfig.from_yaml; the
# adapter block is FrankaSettings (oasis_client/robots/franka.py).
robot: franka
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
  # On the hand: it moves with the end-effector, so it has no fixed extrinsic.
  - name: cam_wrist
    width: 224
    height: 224
    intrinsics: [[160.0, 0.0, 112.0], [0.0, 160.0, 112.0], [0.0, 0.0, 1.0]]
    device: 1
    reconnect: false
safety:
  # These bind, not the arm (docs/robot-client.md, "Tuning the tracking"): at connect the adapter refuses a speed cap
  # (dynamics_factor velocity x franky's 1.7 m/s, 2.5 rad/s) below them, and warns on an acceleration below
  # their speed x control_hz (8 m/s^2, 16 rad/s^2 here).
  max_step_translation_m: 0.02  # 0.4 m/s at 20 Hz (the arm: 0.85 m/s, 9.1 m/s^2)
  max_step_rotation_rad: 0.04  # 0.8 rad/s at 20 Hz (the arm: 1.25 rad/s, 17.5 rad/s^2; 0.06 lagged over a tick)
  # Reachable with the hand pointing down (checked corner by corner in franky-sim); the adapter clamps every
  # target into it, because an unreachable target makes the IK wreck the arm. Raise workspace_min z above
  # your table surface.
  workspace_min: [0.30, -0.25, 0.05]
  workspace_max: [0.60, 0.25, 0.55]
  gripper_debounce_ticks: 3
  watchdog_s: 0.5
  # A camera frame older than this holds the arm and is never sent: two periods of a 30 fps camera, plus jitter.
  max_frame_age_s: 0.1
# Where the operator's `h` (go home) moves the arm, slowly and through the safety clamp: [x, y, z, rx, ry, rz], base
# frame, inside the safety workspace. Without it, `h` is refused with a warning. This is where franky's home joints
# [0, 0, 0, -1.57, 0, 1.57, 0.785] put the hand, as this adapter reports it (measured on franky-sim): pointing down.
home: [0.554, 0.0, 0.521, 3.141593, 0.0, 0.0]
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
  host: 172.16.0.2  # the robot's FCI address (Desk > Settings > Network)
  sim: false  # true for franky-sim (no real-time kernel needed); the real robot needs a PREEMPT_RT kernel
  # Fractions of franky's limits (1.7 m/s, 13 m/s^2, 6500 m/s^3; 2.5 rad/s, 25 rad/s^2, 12500 rad/s^3); a
  # single number scales all three. This follows the clamp's speed within a tick; 0.3 lagged it by 2 ticks.
  dynamics_factor: {velocity: 0.5, acceleration: 0.7, jerk: 0.7}
  gripper: true
  gripper_speed_m_s: 0.05
  gripper_force_n: 20.0
  gripper_open_width_m: 0.08
  connect_timeout_s: 5.0
