"""scenefix companion package."""
