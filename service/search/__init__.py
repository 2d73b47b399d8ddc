"""The query engine.

The index object (`VisualIndex`), scoring, tentative matches, RANSAC, Hough, geometry.
"""
