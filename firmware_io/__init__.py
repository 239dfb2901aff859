"""Device drivers (range camera, conveyor encoder, robot link, panel) and their simulated twins."""
