"""Shared pytest configuration (intentionally empty: tests import the package from the repo root)."""
