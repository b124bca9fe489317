"""The one permission table: what each role may do, and which token scope unlocks what.

Every route declares the permission it needs with ``require(Permission.X)`` (see
``backend.api.deps``); ``tests/backend/core/test_permissions.py`` walks ``app.routes`` and fails
on a route that declares none, then checks every role against this table.

A request made with an API token is allowed a permission only if the owner's role has it
*and* one of the token's scopes covers it, so a token never grants more than its owner's role.
"""

from __future__ import annotations

import enum

from backend.tables import Role


class Permission(enum.StrEnum):
    """Something a route lets a caller do."""

    public = "public"  # anyone, signed in or not (health, login)
    me = "me"  # read one's own account and tokens
    account = "account"  # change one's own password, create and revoke one's own tokens
    users_manage = "users:manage"  # create users, change roles, deactivate
    audit_read = "audit:read"  # read the audit log
    artifacts_read = "artifacts:read"  # download any artifact by content hash
    demonstrations_read = "demonstrations:read"  # list, inspect and export demonstrations
    demonstrations_record = "demonstrations:record"  # drive the arena (teleop) to record
    datasets_read = "datasets:read"
    datasets_write = "datasets:write"  # create datasets (immutable once made)
    models_read = "models:read"  # list models, download checkpoints
    rounds_read = "rounds:read"
    rounds_write = "rounds:write"  # open query rounds
    clips_read = "clips:read"  # any clip and its media (contractors: only clips they hold)
    sketch = "sketch"  # take clips from the sketch queue and submit sketches
    sketches_read = "sketches:read"  # everyone's sketches, exports and statistics
    evaluations_read = "evaluations:read"
    jobs_read = "jobs:read"
    jobs_launch = "jobs:launch"  # launch, cancel and retry jobs
    teleop_lockstep = "teleop:lockstep"  # lockstep teleop for scripted service clients
    dashboard = "dashboard"  # the operator dashboard pages (/admin and its subpages)
    welfare_manage = "welfare:manage"  # see contractors' time on task, cap their daily hours


P = Permission

_READ_ALL = {
    P.audit_read,
    P.artifacts_read,
    P.demonstrations_read,
    P.datasets_read,
    P.models_read,
    P.rounds_read,
    P.clips_read,
    P.sketches_read,
    P.evaluations_read,
    P.jobs_read,
}

ROLE_PERMISSIONS: dict[Role, frozenset[Permission]] = {
    # Contractors see only their own work: clips they hold a lease on, never others' sketches.
    Role.contractor: frozenset({P.public, P.me, P.account, P.demonstrations_record, P.sketch}),
    Role.researcher: frozenset({P.public, P.me, P.account, *_READ_ALL, P.jobs_launch}),
    Role.operator: frozenset(
        {
            P.public,
            P.me,
            P.account,
            *_READ_ALL,
            P.datasets_write,
            P.rounds_write,
            P.jobs_launch,
            P.demonstrations_record,
            P.teleop_lockstep,
            P.dashboard,
            P.welfare_manage,
        }
    ),
    Role.admin: frozenset(Permission),
}

# Which permissions each token scope (``backend.accounts.SCOPES``) unlocks. ``public`` needs
# no scope; a token without "write" can read but changes nothing.
SCOPE_PERMISSIONS: dict[str, frozenset[Permission]] = {
    "read": frozenset({P.me, *_READ_ALL}),
    "write": frozenset(
        {
            P.account,
            P.users_manage,
            P.datasets_write,
            P.rounds_write,
            P.sketch,
            P.demonstrations_record,
            P.welfare_manage,
        }
    ),
    "jobs": frozenset({P.jobs_read, P.jobs_launch}),
    "teleop:lockstep": frozenset({P.demonstrations_record, P.teleop_lockstep}),
}


def role_allows(role: Role, permission: Permission) -> bool:
    """True if the role has the permission."""
    return permission in ROLE_PERMISSIONS[role]


def token_allows(role: Role, scopes: list[str] | tuple[str, ...], permission: Permission) -> bool:
    """True if a token with these scopes, owned by a user with this role, has the permission."""
    if permission == P.public:
        return True
    if not role_allows(role, permission):
        return False
    return any(permission in SCOPE_PERMISSIONS.get(scope, ()) for scope in scopes)


def scopes_for_role(role: Role) -> list[str]:
    """The scopes a user with this role may put on a token: those that grant it something.

    ``teleop:lockstep`` is for operator-issued service tokens only, so it needs the role to
    have lockstep itself, not just the recording it also covers.
    """
    granted = ROLE_PERMISSIONS[role]
    out = []
    for scope, perms in SCOPE_PERMISSIONS.items():
        if scope == "teleop:lockstep" and P.teleop_lockstep not in granted:
            continue
        if perms & granted:
            out.append(scope)
    return out
