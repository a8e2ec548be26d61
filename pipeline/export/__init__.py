"""Exporters: pipeline results written out for other tools (Foxglove MCAP in :mod:`.foxglove`)."""
