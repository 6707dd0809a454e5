"""Sign detector: YOLO-format datasets and labels, metrics (Eq. 1-3) and the CLI."""
