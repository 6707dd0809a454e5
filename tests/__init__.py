"""scenefix tests: may import every package of the project, benchmarks included."""
