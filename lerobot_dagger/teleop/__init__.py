"""Human corrections in simulation: a person watches the policy, takes over with a keyboard, gamepad or SpaceMouse,
corrects, hands back (`session.run_teleop`, `lerobot-dagger teleop`). Devices in `devices`, the controls and the
scripted device in `controls`, the end-effector → joint mapping in `operator`."""
