"""The residual correction head shared by `act_residual` and `diffusion_residual` (CR-DAgger, Xu et al. 2025)."""
