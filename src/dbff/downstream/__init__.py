"""Downstream uses of the maps: IMU traversal-cost labels, the costmap (Table II), encoder clustering."""
