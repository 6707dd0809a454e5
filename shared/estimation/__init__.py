"""The filters and their measurement models: the INS EKFs (filterpy), the relative filter between
the vehicles, Eq. 16 cross fixes, depth odometry, the gimbal tracker. May import
:mod:`shared.geometry`, numpy, scipy, filterpy; no I/O."""
