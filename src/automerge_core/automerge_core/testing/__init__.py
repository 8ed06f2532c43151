"""Synthetic worlds with known answers, for the tests and the benches (not for users).

server_synth: keyframe streams of segments in a random 2-D world (the server's tests).
descriptor_synth: sub-maps of a small town, for the descriptor tests and a tiny training.
"""
