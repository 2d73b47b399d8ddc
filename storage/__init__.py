"""Persistence only: schema, engine, inverted file, image catalogue, keypoints, vocabulary artifact."""
