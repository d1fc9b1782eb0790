"""Learning: networks, goal-conditioned CQL, the CVAE goal models, IRIS and behaviour cloning.

The readable reference code; nothing here imports higoc.kernels (the speed code plugs in from
where a learner is built, higoc.pipeline).
"""
