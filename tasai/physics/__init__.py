"""Physics: what the instrument sees of a magnet - TAS kinematics and Cooper-Nathans resolution
(tas), forward spin-wave backends' base (backend), form factors, the observation model that turns
modes into counts (observation), counting noise, the (Q,E) window, the magnet description and units.
"""
