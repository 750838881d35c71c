"""Running simulations: the host driver (`driver`), vmapped sweeps (`sweep`), derivatives of
outcomes (`gradients`), calibration (`calibrate`) and device sharding (`sharding`)."""
