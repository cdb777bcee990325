"""The application layer: CLI, outputs and reports, plots, video, benchmarks.

Nothing below `app/` imports it; it wires runs (`runtime.simulate`, `layered`, `walk`,
`cooperative`) to files people read.
"""
