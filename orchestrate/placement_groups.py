"""Free the resources a data-parallel trial's dead attempt still holds: the placement groups of this job whose
creator actor is dead (a dead Ray Train controller's; Ray keeps them while the driver's job lives, and Ray Train's
own cleaner needs the dashboard, which our Ray does not start). Tune's reservations are created by the driver, not
by an actor, so they are never touched; nor are detached groups or other jobs'. See docs/sweeps.md, "Running,
interrupting, resuming" ("Data-parallel trials").
"""

from __future__ import annotations


def orphaned_placement_groups() -> list[str]:
    """Hex ids of the live placement groups of this job whose creator actor is dead (needs a connected Ray).
    Such a group serves nobody: the actor that would schedule into it is gone."""
    import ray
    from ray._private import state
    from ray.core.generated import gcs_pb2

    table = gcs_pb2.PlacementGroupTableData
    job = ray.get_runtime_context().get_job_id()
    orphans = []
    for raw in state.state._connect_and_get_accessor().get_placement_group_table():
        group = table.FromString(raw)
        if (group.state != table.REMOVED and not group.is_detached and group.creator_job_id.hex() == job
                and group.creator_actor_dead and not ray.ActorID(group.creator_actor_id).is_nil()):
            orphans.append(group.placement_group_id.hex())
    return orphans


def remove_orphaned_placement_groups() -> list[str]:
    """Remove :func:`orphaned_placement_groups`; returns their hex ids."""
    import ray
    from ray.util.placement_group import PlacementGroup, remove_placement_group

    orphans = orphaned_placement_groups()
    for group_id in orphans:
        remove_placement_group(PlacementGroup(ray.PlacementGroupID.from_hex(group_id)))
    return orphans
