# orbital_manipulation: the embedded default cell, controller and nodes.
# A ROS 2 parameter file: "/**" is shared by every node, the other sections belong to one node.
# Units: SI (m, rad, s) unless the key says _deg. Every key is required; a user file given to
# `orbital_manipulation launch --config FILE` may hold only the keys it changes (it is layered
# over this file, and the merged file is what the nodes get and what the bag stores).
/**:
  ros__parameters:
    cell:
      eye:
        center: [0.0, 0.0, 0.30]     # eye centre c in the world
        radius: 0.012                # r
      microscope:
        objective_height: 0.20       # objective plane above c (optical axis vertical through c)
        pupil_radius: 0.004          # fov study: radius of the eye-fixed pupil opening (8 mm dilated pupil)
        view_half_angle_deg: 8.0     # fov study: cone of rays the objective accepts (~atan(28 mm / 200 mm))
      needle_arm:                    # R1
        urdf: urdf/vs050_instrument.urdf   # relative to the package share folder, or absolute
        tip_frame: instrument_tip
        tip_offset: 0.0              # extra shaft length along the tip frame's z axis
        joint_prefix: needle_arm_    # JointState names = prefix + URDF joint names
        base_xyz: [0.0, 0.40, 0.0]
        base_rpy_deg: [0.0, -15.0, -90.0]
        insertion_polar_deg: 45.0    # insertion point on the eye: polar angle from the top
        insertion_azimuth_deg: 70.0  # ... and azimuth about the vertical from +x
        initial_joints_deg: [0.291, 54.844, 72.877, 0.380, 34.493, 0.0]
        joint_lower_deg: [-170.0, -100.0, -60.0, -265.0, -119.0, -355.0]   # SmartArm limits; [] = URDF
        joint_upper_deg: [170.0, 100.0, 124.0, 265.0, 89.9, 355.0]
        velocity_limit: [0.2, 0.2, 0.2, 0.3, 0.3, 0.5]   # rad/s, far below the VS050's own
        microscope_points: [joint5, flange]              # C_m: wrist and flange
        robot_points: [joint3, joint5, flange]           # C_ro: elbow, wrist, flange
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
      mode: orbital                  # orbital | fixed (conventional fixed RCMs)
      rate_hz: 1000.0                # T = 1 ms (docs/math.md section 2: VFIs leak at 4 ms)
      beta: 0.99                     # priority of the needle task (paper eq. 4)
      eta: 140.0                     # task gain
      damping: 0.001                 # lambda, joint-velocity damping
      joint_limit_gain: 1.0          # eta_j of C_j (joint limits, written into the QP box)
      light_guide_task: damp         # damp: t2d = t2 (constraints move it); hold: keep its initial tip
      rcm_velocity_cost: 0.0         # extension: extra cost on RCM velocity (0 = the paper)
      step_check: true               # discrete-time step check (core/step_check.py); false only to study
                                     # the VFIs' discrete-time leak (campaign's injected violation), never on a robot
      constraints:
        rcm: {safe_distance: 0.0005, gain: 0.01}          # C_R (fixed mode)
        retina: {margin: 0.001, gain: 1.0}                # C_r: |t2| <= r - margin
        eye_wall: {enabled: true, margin: 0.0, gain: 1.0} # C_w (extension, docs/reach.md): needle |t1| <= r - margin;
                                                          # enabled false: exactly the paper's stacks;
                                                          # 0: fundus targets lie on the retina, the needle may touch it
        shaft: {safe_distance: 0.001, gain: 1.0}          # C_s
        trocar: {safe_distance: 0.005, gain: 1.0}         # C_tr (fixed mode)
        microscope: {safe_distance: 0.020, gain: 1.0}     # C_m
        robots: {safe_distance: 0.020, gain: 1.0}         # C_ro
        tip: {safe_distance: 0.008, gain: 1.0}            # C_t: |t1 - t2| <= 8 mm
        illumination: {half_angle_deg: 14.0, gain: 1.0}   # C_i (+ forward cone)
        orbital: {safe_squared_distance: 2.5e-7, gain: 0.1}   # D_OM band, D_safe = (0.5 mm)^2
        rotation: {gain: 1.0, height_fraction: 0.5, min_start_margin: 0.001}  # C_rot1, C_rot2
        orbital_trocar: {safe_distance: 0.005, gain: 1.0} # C'_tr (orbital mode)
      qp:                            # ProxSuite, the main solve (docs/reach.md section 3)
        eps_abs: 1.0e-10             # tolerance
        rho: 1.0e-7                  # proximal rho
        max_iter: 16                 # outer (ALM) iterations ...
        max_iter_in: 10              # ... and inner (Newton) iterations of each: the main solve's bounded cost;
                                     # beyond it the solve is retried cold within the step budget
        backend: primal_dual_ldlt    # ProxSuite's dense factorisation (primal_dual_ldlt | primal_ldlt | automatic):
                                     # its automatic choice for 12 variables and 36 rows, primal_ldlt, failed 1.3 % of
                                     # the warm main solves of a closed loop, primal_dual_ldlt none (docs/reach.md sec. 3)
      step_budget:                   # bounded step time (docs/reach.md): the retry and the step check's re-solves
        max_iter: 4000               # ProxSuite iterations of all of a step's extra solves together (a retry at most
                                     # 100, a re-solve 300): the step check's whole sequence fits (13 re-solves)
        time_fraction: 0.5           # ... and the wall time of the step before an extra solve may start, times T;
                                     # beyond either the arms hold ("step overrun"). Time only where the caller
                                     # gives the controller a clock (the nodes); offline runs count iterations only
        retry_fraction: 1.5          # ... and the retry of a failed main solve: it may run until this long after the step
                                     # began, times T (less than vfi_controller.step_deadline, beyond which a step is
                                     # dropped); one not converged by then holds ("step overrun") and goes on in the
                                     # next step from its own iterate (the arms held still at the same q); >= 0.5

# ---------------------------------------------------------------- robot-side nodes
/**/arm_interface:                  # every arm: backend ros2_control | sas, a real arm behind its driver
  ros__parameters:                  # (devices/driver_guard.py); relative names resolve in the arm's namespace
    state_timeout: 0.05              # s without a fresh, finite state -> hold
    tracking_tolerance: 0.005        # rad: measured state vs the reference the set-points define, any joint ...
    tracking_timeout: 0.1            # ... for this long -> hold (the arm is not following)
    connect_timeout: 10.0            # s to wait for the driver's first state (0 = for ever)
    ros2_control:
      command_topic: forward_position_controller/commands   # = /needle_arm/forward_position_controller/commands
      state_topic: joint_states      # = /needle_arm/joint_states (light_guide_arm: /light_guide_arm/...)
      joints: [joint1, joint2, joint3, joint4, joint5, joint6]   # the driver's names, in its controller's order
      period: 0.008                  # s: the driver's update period (DENSO b-CAP slave mode: 8 ms)
    sas:
      prefix: sas_driver             # = /needle_arm/sas_driver: <prefix>/set/target_joint_positions ...
      period: 0.004
/needle_arm/arm_interface:
  ros__parameters:
    arm: needle_arm
    backend: sim                     # sim (kinematic integration) | ros2_control | sas (its driver, below)
    rate_hz: 100.0                   # measured_js (and integration of velocity commands); also at once after
                                     # every servo_jp set-point, i.e. at the control rate while the controller runs
    cp_rate_hz: 100.0                # measured_cp (tip pose)
    command_timeout: 0.01            # s without servo_jp -> hold still
/light_guide_arm/arm_interface:
  ros__parameters:
    arm: light_guide_arm
    backend: sim
    rate_hz: 100.0
    cp_rate_hz: 100.0
    command_timeout: 0.01
/**/vfi_controller:
  ros__parameters:
    state_timeout: 0.05              # s: older joint states -> hold still
    step_timeout: 0.05               # s: lockstep, wait at most this for an arm to reach its set-point
    publish_rate_hz: 100.0           # /controller/margins, /controller/status, /controller/rcm
    step_deadline: 2.0               # x T: a step that took longer (wall clock) is dropped: hold "step overrun"
    publish_description: true        # latched /robot_description
/**/control_host:                   # the composed layout (docs/control_host.md)
  ros__parameters:
    sched_priority: 50               # SCHED_FIFO priority of the loop thread (1-99; needs root or CAP_SYS_NICE, else
                                     # one warning and normal scheduling, as ros2_control's controller manager); 0 = normal
    cpu_affinity: [1]                # CPUs for the loop thread ([] = any); the host's other threads avoid them. A CPU
                                     # the machine does not have: one warning, any CPU
    publisher_cpus: loop             # the publisher thread on the loop's CPUs (it runs in the loop's sleep, so the
                                     # two never contend for the GIL across CPUs) or on the others (docs/control_host.md)
    cpu_dma_latency_us: 0            # PM QoS (/dev/cpu_dma_latency) while the host runs: 0 keeps idle CPUs out of
                                     # sleep states, so the loop wakes on a warm core (-1: leave the OS alone)
    gil_reserve_us: 200.0            # the loop thread takes the GIL this long before each deadline and keeps it
                                     # to the cycle's end: it starts on time whatever the host's other threads do (0: off)
    publish_queue: 1000              # cycles the publisher thread may lag behind before records are dropped
    record_full_rate: true           # /controller/servo_jp and /controller/measured_js every cycle (the replay's record)
    record_batch: 10                 # ... as trajectory_msgs/JointTrajectory, one point per cycle, this many per message
    hosted_bridge: true              # the haptic_bridge node runs in this process and hands its target to the loop
                                     # (false: a bridge elsewhere publishes /needle_arm/servo_cp, which the host reads)
/**/eye_model:
  ros__parameters:
    rate_hz: 30.0                    # /eye/measured_cp, /eye/angle, /eye/tilt
    markers_rate_hz: 10.0            # /eye/markers (a display's; at most rate_hz)
    instrument_length: 0.03          # m of shaft drawn from each tip
/**/recorder:
  ros__parameters:
    bag_path: ""                     # "" -> bags/om_<UTC date-time>
    topics: []                       # [] -> every contracted topic
    config_path: ""                  # the launcher passes the merged parameter file; "" -> own parameters

# ---------------------------------------------------------------- operator-side nodes
/**/haptic_bridge:
  ros__parameters:
    scale: 0.1                       # device ~100 mm -> needle ~10 mm
    rotation_rpy_deg: [0.0, 0.0, 0.0]   # device -> world; a Geomagic Touch (y up): [90.0, 0.0, 0.0]
    cutoff_hz: 6.0                   # first-order tremor low-pass (tremor: 8-12 Hz)
    max_speed: 0.01                  # m/s of the needle target
    clamp_margin: 0.002              # target kept in the ball |x - c| <= r - margin
    timeout: 0.1                     # s without a good device sample -> hold
    max_jump: 0.02                   # m of device motion between two samples -> reject
    max_age: 0.5                     # s: device samples stamped earlier -> reject (stale)
    clutch_button: 0                 # Joy button held = engaged
    watchdog_rate_hz: 20.0           # silence check; holds re-sent while not following
    frame_id: world
    force:                           # /touch/servo_cf: pushes the hand back when a constraint holds the needle
      enabled: true
      max_force: 3.3                 # N: saturation (a Geomagic Touch's peak force)
      rate_limit: 50.0               # N/s: the force changes at most 0.5 N per 10 ms
      onset: 0.002                   # m: binding margin where the force begins (full at 0)
      onset_rad: 0.05                # rad: the same for C_i (an angle)
      deadband: 0.0005               # m: hand-to-needle error of free motion (filter and tracking lag)
      full: 0.003                    # m: hand-to-needle error of full force
      cutoff_hz: 4.0                 # low-pass of the force: the QP's active-set chatter must not buzz
      timeout: 0.2                   # s: older controller status/margins or needle tip -> zero force
      ignore: [D_OM]                 # margins that never bind the needle (the D_OM band sits at its edge)
/**/touch_device:
  ros__parameters:
    pattern: circle                  # circle | raster | csv
    rate_hz: 100.0                   # /touch/measured_cp (a real Touch: up to 1 kHz)
    buttons_rate_hz: 10.0            # /touch/buttons (and at once on every change)
    home: [0.0, 0.0, 0.0]            # m, device frame (motion is relative: the bridge anchors)
    clutch_schedule: [0.5, 1.0e+9]    # s: [t_on, t_off, ...], clutch held in between
    frame_id: touch_base
    wait_for_subscriber: true
    wait_for: {measured_cp: [], buttons: []}   # node names that must subscribe first (launch: its recorder, the bridge)
    sched_priority: 40               # SCHED_FIFO priority of its sampling thread, as a real device driver's servo
                                     # thread (needs root or CAP_SYS_NICE, else one warning); 0 = normal scheduling
    circle: {radius: 0.03, period: 8.0}            # 30 mm device circle -> 3 mm needle circle
    raster: {width: 0.06, height: 0.06, spacing: 0.01, speed: 0.02, center_offset: [-0.03, 0.0, 0.0]}
    csv: {file: "", loop: true}      # t,x,y,z[,qx,qy,qz,qw][,clutch] in s and m
/**/viewer:
  ros__parameters:
    port: 8080                       # http://127.0.0.1:8080 (served on this machine only; next free port if taken)
    rate_hz: 30.0                    # redraw (3D scene, numbers): 1..60 Hz
    image_rate_hz: 5.0               # microscope panel
    panel_pixels: 120
    needle_js_topic: needle_arm/measured_js          # raw, depth 1, read at the redraw only
    light_guide_js_topic: light_guide_arm/measured_js
    eye_topic: eye/measured_cp
    eye_angle_topic: eye/angle
    status_topic: controller/status
    description_topic: robot_description
