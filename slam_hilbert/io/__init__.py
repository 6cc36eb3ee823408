"""Log input and output: MCAP (ROS 2 and Foxglove), CARMEN, TUM trajectories, map files."""
