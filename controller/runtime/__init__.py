"""Processes and messaging: the runtime, the controller and adaptation processes, real-time
scheduling, the canary, headless trials.
"""
