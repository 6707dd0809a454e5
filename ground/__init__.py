"""scenefix ground package."""
