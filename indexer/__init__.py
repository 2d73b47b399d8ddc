"""Images → index entries.

Decoding, SIFT, the vocabulary tree, descriptor codes, tf-idf weighting, the bulk build.
"""
