"""The `act_residual` policy type: a residual head on a frozen `act` checkpoint (`lerobot_dagger.policies.residual`)."""
