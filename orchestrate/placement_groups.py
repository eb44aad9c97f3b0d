"""Free the resources a data-parallel trial's dead attempt still holds.

A data-parallel trial (``workers > 1``) runs a Ray Train ``TorchTrainer`` inside its Tune trial process. Ray
Train's controller actor creates the placement group that reserves the workers' CPUs and GPUs. When the Tune
trial's process dies (SIGKILL, OOM), the controller and the workers die with it, but the placement group does
not: Ray removes a placement group only once both its creator actor and its creator's job are dead, and the job
(the sweep's driver) is alive. Ray Train starts a detached ``PlacementGroupCleaner`` for exactly this case, but
that cleaner asks Ray's state API whether the controller lives, and the state API is served by the dashboard,
which our local Ray does not start (nor does a cluster started with ``--include-dashboard=false``): the cleaner
never gets an answer, the reservation stays, and the retried trial waits for resources forever.

:func:`remove_orphaned_placement_groups` does the cleaner's job from the GCS's own table, which needs no
dashboard: it removes every placement group of this job whose creator was an actor that is dead. Such a group
serves nobody (the actor that would schedule into it is gone). The groups Tune reserves for its trials are
created by the driver, not by an actor, so they are never touched; nor are detached groups or other jobs'.
"""

from __future__ import annotations


def orphaned_placement_groups() -> list[str]:
    """Hex ids of the live placement groups of this job whose creator actor is dead (needs a connected Ray)."""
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
