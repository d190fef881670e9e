/**/recorder:
  ros__parameters:
    topics: [/touch/measured_cp, /touch/buttons, /needle_arm/servo_cp, /haptic/status,
             /needle_arm/measured_js, /light_guide_arm/measured_js, /needle_arm/servo_jp, /light_guide_arm/servo_jp,
             /needle_arm/measured_cp, /light_guide_arm/measured_cp, /needle_arm/status, /light_guide_arm/status,
             /eye/measured_cp, /eye/angle, /eye/tilt, /controller/status, /controller/margins,
             /controller/margin_names, /controller/mode, /controller/registration, /controller/servo_jp,
             /controller/measured_js, /diagnostics]
