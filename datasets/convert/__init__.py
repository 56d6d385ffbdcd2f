"""Conversions between shards and other layouts: the shared import job, from-bop, from-ycbv, from-
linemod, export-bop."""
