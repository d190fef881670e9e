# orbital_manipulation: the embedded default cell, controller and nodes.
# A ROS 2 parameter file: "/**" is shared by every node, the other sections belong to one node.
# Every key is required; a user file given to `orbital_manipulation launch --config FILE` may hold
# only the keys it changes (it is layered over this file, and the merged file is what the nodes get
# and what the bag stores). Type, range, unit and meaning of every key: orbital_manipulation/core/parameters.py,
# rendered in docs/reference/parameters.md. Units: SI (m, rad, s) unless the key says _deg.
/**:
  ros__parameters:
    cell:
      eye:
        center: [0.0, 0.0, 0.30]
        radius: 0.012
      microscope:
        objective_height: 0.20
        pupil_radius: 0.004          # an 8 mm dilated pupil
        view_half_angle_deg: 8.0     # ~atan(28 mm / 200 mm)
      needle_arm:                    # R1
        urdf: urdf/vs050_instrument.urdf
        tip_frame: instrument_tip
        tip_offset: 0.0
        joint_prefix: needle_arm_
        base_xyz: [0.0, 0.40, 0.0]
        base_rpy_deg: [0.0, -15.0, -90.0]
        insertion_polar_deg: 45.0
        insertion_azimuth_deg: 70.0
        initial_joints_deg: [0.291, 54.844, 72.877, 0.380, 34.493, 0.0]
        joint_lower_deg: [-170.0, -100.0, -60.0, -265.0, -119.0, -355.0]   # SmartArm limits
        joint_upper_deg: [170.0, 100.0, 124.0, 265.0, 89.9, 355.0]
        velocity_limit: [0.2, 0.2, 0.2, 0.3, 0.3, 0.5]
        microscope_points: [joint5, flange]              # wrist and flange
        robot_points: [joint3, joint5, flange]           # elbow, wrist, flange
      light_guide_arm:               # R2
        urdf: urdf/vs050_instrument.urdf
        tip_frame: instrument_tip
        tip_offset: 0.0
        joint_prefix: light_guide_arm_
        base_xyz: [0.0, -0.40, 0.0]
        base_rpy_deg: [0.0, -15.0, 90.0]
        insertion_polar_deg: 45.0
        insertion_azimuth_deg: 290.0
        initial_joints_deg: [-0.255, 59.338, 60.319, -0.383, 54.248, 0.0]
        joint_lower_deg: [-170.0, -100.0, -60.0, -265.0, -119.0, -355.0]
        joint_upper_deg: [170.0, 100.0, 124.0, 265.0, 89.9, 355.0]
        velocity_limit: [0.2, 0.2, 0.2, 0.3, 0.3, 0.5]
        microscope_points: [joint5, flange]
        robot_points: [joint3, joint5, flange]
    controller:
      mode: orbital
      rate_hz: 1000.0                # T = 1 ms
      beta: 0.99
      eta: 140.0
      damping: 0.001
      joint_limit_gain: 1.0
      light_guide_task: damp
      rcm_velocity_cost: 0.0
      step_check: true
      constraints:                   # the VFIs (docs/reference/math.md section 5)
        rcm: {safe_distance: 0.0005, gain: 0.01}
        retina: {margin: 0.001, gain: 1.0}
        eye_wall: {enabled: true, margin: 0.0, gain: 1.0}
        shaft: {safe_distance: 0.001, gain: 1.0}
        trocar: {safe_distance: 0.005, gain: 1.0}
        microscope: {safe_distance: 0.020, gain: 1.0}
        robots: {safe_distance: 0.020, gain: 1.0}
        tip: {safe_distance: 0.008, gain: 1.0}
        illumination: {half_angle_deg: 14.0, gain: 1.0}
        orbital: {safe_squared_distance: 2.5e-7, gain: 0.1}   # D_safe = (0.5 mm)^2
        rotation: {gain: 1.0, height_fraction: 0.5, min_start_margin: 0.001}
        orbital_trocar: {safe_distance: 0.005, gain: 1.0}
      qp:                            # ProxSuite, the main solve (docs/reference/reach.md section 3)
        eps_abs: 1.0e-10
        rho: 1.0e-7
        max_iter: 16
        max_iter_in: 10
        backend: primal_dual_ldlt    # ProxSuite's automatic choice here, primal_ldlt, failed 1.3 % of warm solves
      step_budget:                   # bounded step time (docs/reference/reach.md): the retry and the step check's re-solves
        max_iter: 4000               # a retry at most 100, a re-solve 300: the step check's whole sequence fits
        time_fraction: 0.5
        retry_fraction: 1.5          # below vfi_controller.step_deadline, beyond which a step is dropped

# ---------------------------------------------------------------- robot-side nodes
/**/arm_interface:                  # both arms; used by backend ros2_control | sas (docs/reference/drivers.md)
  ros__parameters:                  # relative topic names resolve in the arm's namespace (/needle_arm/...)
    state_timeout: 0.05
    tracking_tolerance: 0.005
    tracking_timeout: 0.1
    connect_timeout: 10.0
    sched_priority: 45               # distributed layout: as a driver's servo thread, below the host's loop (50)
    ros2_control:
      command_topic: forward_position_controller/commands
      state_topic: joint_states
      joints: [joint1, joint2, joint3, joint4, joint5, joint6]
      period: 0.008                  # DENSO b-CAP slave mode: 8 ms
    sas:
      prefix: sas_driver
      period: 0.004
/needle_arm/arm_interface:
  ros__parameters:
    arm: needle_arm
    backend: sim
    rate_hz: 100.0
    cp_rate_hz: 100.0
    command_timeout: 0.01
/light_guide_arm/arm_interface:
  ros__parameters:
    arm: light_guide_arm
    backend: sim
    rate_hz: 100.0
    cp_rate_hz: 100.0
    command_timeout: 0.01
/**/vfi_controller:
  ros__parameters:
    state_timeout: 0.05
    step_timeout: 0.05
    publish_rate_hz: 100.0
    step_deadline: 2.0
    publish_description: true
/**/control_host:                   # the composed layout (docs/reference/control_host.md)
  ros__parameters:
    sched_priority: 50               # needs root or CAP_SYS_NICE, else one warning and normal scheduling
    cpu_affinity: [1]                # a CPU the machine does not have: one warning, any CPU
    publisher_cpus: loop             # it runs in the loop's sleep: the two never contend for the GIL across CPUs
    cpu_dma_latency_us: 0            # 0 keeps idle CPUs out of sleep states: the loop wakes on a warm core
    gil_reserve_us: 200.0
    publish_queue: 1000
    record_full_rate: true
    record_batch: 10
    hosted_bridge: true              # false: a bridge elsewhere publishes /needle_arm/servo_cp, which the host reads
/**/eye_model:
  ros__parameters:
    rate_hz: 30.0
    markers_rate_hz: 10.0
    instrument_length: 0.03
/**/recorder:
  ros__parameters:
    bag_path: ""
    topics: []
    config_path: ""                  # the launcher passes the merged parameter file

# ---------------------------------------------------------------- operator-side nodes
/**/haptic_bridge:
  ros__parameters:
    scale: 0.1                       # device ~100 mm -> needle ~10 mm
    rotation_rpy_deg: [0.0, 0.0, 0.0]
    cutoff_hz: 6.0
    max_speed: 0.01
    clamp_margin: 0.002
    timeout: 0.1
    max_jump: 0.02
    max_age: 0.5
    clutch_button: 0
    watchdog_rate_hz: 20.0
    frame_id: world
    input: pose                      # launch --input spacenav sets spacenav
    spacenav: {max_speed: 0.005, deadband: 0.1}   # hold button 0 and push the puck
    force:                           # /touch/servo_cf: pushes the hand back when a constraint holds the needle
      enabled: true
      max_force: 3.3
      rate_limit: 50.0               # at most 0.5 N per 10 ms
      onset: 0.002
      onset_rad: 0.05
      deadband: 0.0005
      full: 0.003
      cutoff_hz: 4.0
      timeout: 0.2
      ignore: [D_OM]                 # the D_OM band sits at its edge
/**/touch_device:
  ros__parameters:
    pattern: circle
    rate_hz: 100.0
    buttons_rate_hz: 10.0
    home: [0.0, 0.0, 0.0]            # motion is relative: the bridge anchors
    clutch_schedule: [0.5, 1.0e+9]
    frame_id: touch_base
    wait_for_subscriber: true
    wait_for: {measured_cp: [], buttons: []}   # launch: its recorder, the bridge
    sched_priority: 40               # as a real device driver's servo thread (needs root or CAP_SYS_NICE)
    circle: {radius: 0.03, period: 8.0}            # 30 mm device circle -> 3 mm needle circle
    raster: {width: 0.06, height: 0.06, spacing: 0.01, speed: 0.02, center_offset: [-0.03, 0.0, 0.0]}
    csv: {file: "", loop: true}
/**/viewer:
  ros__parameters:
    port: 8080                       # served on this machine only
    rate_hz: 30.0
    image_rate_hz: 5.0
    panel_pixels: 120
    needle_js_topic: needle_arm/measured_js          # raw, depth 1, read at the redraw only
    light_guide_js_topic: light_guide_arm/measured_js
    eye_topic: eye/measured_cp
    eye_angle_topic: eye/angle
    status_topic: controller/status
    description_topic: robot_description
