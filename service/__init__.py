"""The query engine, the HTTP API, the evaluation and the command line, over `indexer` and `storage`."""
