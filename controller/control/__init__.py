"""What runs inside a 100 Hz tick: the loop, the torque guard, the torque profiles, online
statistics and gait-event detection.
"""
