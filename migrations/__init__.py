"""Alembic migrations of the experiment store; applied by service.store.upgrade."""
