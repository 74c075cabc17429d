"""Each trial keeps its whole spec (every option as the clinician asked for it).

``trials.spec`` holds ``TrialSpec.record()`` as JSON, so a trial option added later needs
no column of its own to be kept, exported and shown. Trials stored before are left NULL.

Revision ID: 0005_trial_spec
Revises: 0004_science
Create Date: 2026-12-21 15:00:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005_trial_spec"
down_revision: str | None = "0004_science"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("spec", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("spec")
