"""Reporting: progress display, plots, cost tables (above core; may use rich and matplotlib)."""
