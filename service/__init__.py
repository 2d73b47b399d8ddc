"""The query engine, the HTTP API, the evaluation and the command line.

All of them over `indexer` and `storage`.
"""
