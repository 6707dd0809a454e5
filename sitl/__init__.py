"""scenefix sitl package."""
