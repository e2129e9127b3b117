"""Shared test setup."""
import bench.configs  # noqa: F401  (registers the resolvers the configs use, for tests composing them directly)
