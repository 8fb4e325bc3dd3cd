"""Config overrides that shrink `tiny` for tests whose subject is not the depth of the model.

XLA's compile time (and the ONNX exporter's tracing time) grows with the number of ops: one
block per stage and one agent level keep every module kind of tiny's tree (lane and agent
encoders, blocks, interaction, decoder, frozen block, streams) at about half of its compile.
"""

# every module kind, one of each; tiny's three frames
ONE_BLOCK = ("model.encoder_depth=1", "model.agent_dims=[32]", "model.agent_depths=[1]",
             "model.agent_heads=[4]", "model.agent_kernels=[3]", "model.interaction_blocks=1")

# the same on one sub-scene (one frame: no stream between frames)
ONE_FRAME = ("data.split_points=[50]", *ONE_BLOCK)
