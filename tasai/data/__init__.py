"""Data: what was measured, in and out - the append-only run log, NeXus NXtas files, CSV/TSV data
files and refitting a data file.
"""
