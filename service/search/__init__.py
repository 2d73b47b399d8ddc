"""The query engine: the index object (`VisualIndex`), scoring, tentative matches, RANSAC, Hough, geometry."""
