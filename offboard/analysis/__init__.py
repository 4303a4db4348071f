"""Runs of the shipped code against the thesis: ``offboard compare`` (flights x settings on the
mock, tables, overlays) and ``offboard report`` (docs/results.md from run folders).
"""
