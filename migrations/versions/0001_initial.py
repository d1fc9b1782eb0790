"""Initial schema: sweeps, runs, results, metrics (learning curves), artifacts and their uses.

Revision ID: 0001
Revises:
Create Date: 2026-12-12 05:01:35.117791
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "sweeps",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("request", sa.JSON(), nullable=False),
        sa.Column("request_hash", sa.String(length=64), nullable=False),
        sa.Column("idempotency_key", sa.String(length=200), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("idempotency_key"),
    )
    op.create_table(
        "runs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("sweep_id", sa.Integer(), nullable=True),
        sa.Column("config", sa.JSON(), nullable=False),
        sa.Column("config_hash", sa.String(length=64), nullable=False),
        sa.Column("group_key", sa.String(length=64), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("max_attempts", sa.Integer(), nullable=False),
        sa.Column("lease_owner", sa.String(length=200), nullable=True),
        sa.Column("lease_expires_at", sa.DateTime(), nullable=True),
        sa.Column("run_after", sa.DateTime(), nullable=False),
        sa.Column("cancel_requested", sa.Boolean(), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("started_at", sa.DateTime(), nullable=True),
        sa.Column("finished_at", sa.DateTime(), nullable=True),
        sa.Column("task", sa.String(length=100), nullable=False),
        sa.Column("quality", sa.String(length=20), nullable=False),
        sa.Column("algo", sa.String(length=20), nullable=False),
        sa.Column("label", sa.String(length=200), nullable=False),
        sa.Column("horizon", sa.BigInteger(), nullable=True),
        sa.Column("goal_period", sa.BigInteger(), nullable=True),
        sa.Column("goal_noise_prob", sa.Float(), nullable=True),
        sa.Column("beta", sa.Float(), nullable=True),
        sa.Column("prior_weight", sa.Float(), nullable=True),
        sa.Column("goal_model", sa.String(length=20), nullable=True),
        sa.Column("preset", sa.String(length=20), nullable=False),
        sa.Column("seed", sa.BigInteger(), nullable=False),
        sa.ForeignKeyConstraint(
            ["sweep_id"],
            ["sweeps.id"],
        ),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("sweep_id", "config_hash", name="uq_runs_sweep_config"),
    )
    with op.batch_alter_table("runs", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_runs_algo"), ["algo"], unique=False)
        batch_op.create_index(batch_op.f("ix_runs_beta"), ["beta"], unique=False)
        batch_op.create_index("ix_runs_claim", ["status", "run_after"], unique=False)
        batch_op.create_index(batch_op.f("ix_runs_config_hash"), ["config_hash"], unique=False)
        batch_op.create_index(batch_op.f("ix_runs_goal_model"), ["goal_model"], unique=False)
        batch_op.create_index(batch_op.f("ix_runs_goal_noise_prob"), ["goal_noise_prob"], unique=False)
        batch_op.create_index(batch_op.f("ix_runs_goal_period"), ["goal_period"], unique=False)
        batch_op.create_index(batch_op.f("ix_runs_group_key"), ["group_key"], unique=False)
        batch_op.create_index(batch_op.f("ix_runs_horizon"), ["horizon"], unique=False)
        batch_op.create_index(batch_op.f("ix_runs_label"), ["label"], unique=False)
        batch_op.create_index(batch_op.f("ix_runs_preset"), ["preset"], unique=False)
        batch_op.create_index(batch_op.f("ix_runs_prior_weight"), ["prior_weight"], unique=False)
        batch_op.create_index(batch_op.f("ix_runs_quality"), ["quality"], unique=False)
        batch_op.create_index(batch_op.f("ix_runs_seed"), ["seed"], unique=False)
        batch_op.create_index(batch_op.f("ix_runs_sweep_id"), ["sweep_id"], unique=False)
        batch_op.create_index(batch_op.f("ix_runs_task"), ["task"], unique=False)

    op.create_table(
        "artifacts",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(length=40), nullable=False),
        sa.Column("key", sa.String(length=200), nullable=False),
        sa.Column("path", sa.Text(), nullable=False),
        sa.Column("size_bytes", sa.BigInteger(), nullable=False),
        sa.Column("built_by_run_id", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["built_by_run_id"],
            ["runs.id"],
        ),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("kind", "key", name="uq_artifacts_kind_key"),
    )
    with op.batch_alter_table("artifacts", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_artifacts_kind"), ["kind"], unique=False)

    op.create_table(
        "metrics",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("step", sa.BigInteger(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("value", sa.Float(), nullable=False),
        sa.ForeignKeyConstraint(
            ["run_id"],
            ["runs.id"],
        ),
        sa.PrimaryKeyConstraint("id"),
    )
    with op.batch_alter_table("metrics", schema=None) as batch_op:
        batch_op.create_index("ix_metrics_run_name_step", ["run_id", "name", "step"], unique=False)

    op.create_table(
        "results",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("normalized_score", sa.Float(), nullable=False),
        sa.Column("mean_return", sa.Float(), nullable=False),
        sa.Column("collision_rate", sa.Float(), nullable=False),
        sa.Column("success_rate", sa.Float(), nullable=False),
        sa.Column("episodes", sa.Integer(), nullable=False),
        sa.Column("returns", sa.JSON(), nullable=False),
        sa.Column("extra", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["run_id"],
            ["runs.id"],
        ),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("run_id"),
    )
    op.create_table(
        "artifact_uses",
        sa.Column("artifact_id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("used_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["artifact_id"],
            ["artifacts.id"],
        ),
        sa.ForeignKeyConstraint(
            ["run_id"],
            ["runs.id"],
        ),
        sa.PrimaryKeyConstraint("artifact_id", "run_id"),
    )


def downgrade() -> None:
    op.drop_table("artifact_uses")
    op.drop_table("results")
    with op.batch_alter_table("metrics", schema=None) as batch_op:
        batch_op.drop_index("ix_metrics_run_name_step")

    op.drop_table("metrics")
    with op.batch_alter_table("artifacts", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_artifacts_kind"))

    op.drop_table("artifacts")
    with op.batch_alter_table("runs", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_runs_task"))
        batch_op.drop_index(batch_op.f("ix_runs_sweep_id"))
        batch_op.drop_index(batch_op.f("ix_runs_seed"))
        batch_op.drop_index(batch_op.f("ix_runs_quality"))
        batch_op.drop_index(batch_op.f("ix_runs_prior_weight"))
        batch_op.drop_index(batch_op.f("ix_runs_preset"))
        batch_op.drop_index(batch_op.f("ix_runs_label"))
        batch_op.drop_index(batch_op.f("ix_runs_horizon"))
        batch_op.drop_index(batch_op.f("ix_runs_group_key"))
        batch_op.drop_index(batch_op.f("ix_runs_goal_period"))
        batch_op.drop_index(batch_op.f("ix_runs_goal_noise_prob"))
        batch_op.drop_index(batch_op.f("ix_runs_goal_model"))
        batch_op.drop_index(batch_op.f("ix_runs_config_hash"))
        batch_op.drop_index("ix_runs_claim")
        batch_op.drop_index(batch_op.f("ix_runs_beta"))
        batch_op.drop_index(batch_op.f("ix_runs_algo"))

    op.drop_table("runs")
    op.drop_table("sweeps")
