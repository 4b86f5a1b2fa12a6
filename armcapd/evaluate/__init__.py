"""Comparison with optical motion capture (Vicon): import, time sync, alignment, metrics, figures.

Import: :mod:`.takes` picks the reader by suffix, :mod:`.nexus_csv` (Vicon's ASCII export, read
and written) and :mod:`.c3d` (through the optional ezc3d) each hand over a :class:`.take.Take`.
"""
