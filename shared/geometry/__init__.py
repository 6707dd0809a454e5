"""Pure math: numbers in, numbers out (numpy, scipy, pymap3d; OpenCV only for the homography's
decomposition in ``scene_fix_geometry``). No I/O, nothing of the project above this package."""
