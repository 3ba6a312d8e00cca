"""The `diffusion_residual` policy type: a residual head on a frozen `diffusion` checkpoint."""
