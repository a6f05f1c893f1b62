"""The project's procedural world: a synthetic street rendered with OpenCV, and its writer
as a dataset in the nuScenes layout.

Nothing here is imported by `import runtime`: the runtime that goes onto a vehicle does not
carry the world. The demo, the benchmarks, the tests and `sparse4d-synth` use it.
"""
