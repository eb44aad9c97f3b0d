"""Placement groups a dead actor created are found and removed; nobody else's are (orchestrate.placement_groups)."""

from __future__ import annotations

import time

import pytest

from orchestrate.placement_groups import orphaned_placement_groups, remove_orphaned_placement_groups

pytestmark = pytest.mark.ray


def test_only_the_groups_of_a_dead_creator_actor_are_orphans_and_removed(ray_session):
    ray = ray_session
    from ray.util.placement_group import PlacementGroup, placement_group, placement_group_table, remove_placement_group

    @ray.remote(num_cpus=0)
    class Creator:
        def make(self) -> str:
            group = placement_group([{"CPU": 0.01}])
            ray.get(group.ready())
            return group.id.hex()

    live, doomed = Creator.remote(), Creator.remote()
    live_group, dead_group = ray.get(live.make.remote()), ray.get(doomed.make.remote())
    driver_group = placement_group([{"CPU": 0.01}])  # what Tune's trial reservations are: the driver's
    ray.get(driver_group.ready())
    assert dead_group not in orphaned_placement_groups()  # its creator still lives
    ray.kill(doomed)
    deadline = time.time() + 30
    while dead_group not in orphaned_placement_groups():  # the GCS marks the creator dead shortly after
        assert time.time() < deadline, "the dead actor's placement group never became an orphan"
        time.sleep(0.2)
    orphans = orphaned_placement_groups()
    assert live_group not in orphans and driver_group.id.hex() not in orphans
    assert placement_group_table(PlacementGroup(ray.PlacementGroupID.from_hex(dead_group)))["state"] == "CREATED"

    assert dead_group in remove_orphaned_placement_groups()
    assert placement_group_table(PlacementGroup(ray.PlacementGroupID.from_hex(dead_group)))["state"] == "REMOVED"
    assert placement_group_table(PlacementGroup(ray.PlacementGroupID.from_hex(live_group)))["state"] == "CREATED"
    assert placement_group_table(driver_group)["state"] == "CREATED"
    ray.kill(live)
    remove_placement_group(PlacementGroup(ray.PlacementGroupID.from_hex(live_group)))
    remove_placement_group(driver_group)
