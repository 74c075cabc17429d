"""What learns: the side adapter, the gait manifold, the replay strategies, the adaptation
schedule.
"""
