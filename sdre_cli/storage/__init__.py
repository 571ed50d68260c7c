"""Storage: Parquet files with provenance, written atomically."""
