"""The `kpgen` command line."""
