"""Images → index entries: decoding, SIFT, the vocabulary tree, descriptor codes, tf-idf weighting, the bulk build."""
