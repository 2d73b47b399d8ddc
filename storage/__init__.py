"""Persistence only.

Schema, engine, inverted file, image catalogue, keypoints, vocabulary artifact.
"""
