"""The simulated world: model-(1) physics, ground contact and touchdown, and the SITL's configuration."""
