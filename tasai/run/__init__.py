"""Run: one experiment - the controller loop, the zenoh bus, seed streams
and progress.
"""
