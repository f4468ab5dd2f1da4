"""The scene graph: what perception hands to the policy (the exact structure the OPA policy consumes)."""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Dict, Iterator, Optional, Tuple

from opa_tasks.poses import Pose


@dataclass(frozen=True)
class ObjectNode:
    """One object the robot knows about.

    object_id: index of the object in the task's catalogue. name: its catalogue name.
    pose: world pose (m, wxyz). radius: radius of influence (m) from the catalogue.
    confidence: 1.0 for a fresh measurement, decaying while the object is only tracked.
    cameras: names of the cameras whose images gave the pose this step (empty when tracked).
    fresh: True if measured this step, False if carried over from an earlier measurement.
    age: steps since the pose was last measured (0 when fresh).
    """

    object_id: int
    name: str
    pose: Pose
    radius: float
    confidence: float = 1.0
    cameras: Tuple[str, ...] = ()
    fresh: bool = True
    age: int = 0


@dataclass(frozen=True)
class SceneGraph:
    """Objects of a scene in the world frame. `source` is "perception" or "ground_truth"."""

    nodes: Tuple[ObjectNode, ...]
    source: str = "perception"
    step: int = 0
    missing: Tuple[str, ...] = ()  # catalogue objects never seen so far
    stale: Tuple[str, ...] = ()  # tracked objects whose confidence decayed below the tracker's threshold
    warnings: Tuple[str, ...] = ()  # problems met while building the graph (bad depth, unknown tag ids, ...)

    def __iter__(self) -> Iterator[ObjectNode]:
        return iter(self.nodes)

    def __len__(self) -> int:
        return len(self.nodes)

    def names(self) -> Tuple[str, ...]:
        return tuple(n.name for n in self.nodes)

    def get(self, name: str) -> Optional[ObjectNode]:
        for n in self.nodes:
            if n.name == name:
                return n
        return None

    def poses(self) -> Dict[str, Pose]:
        return {n.name: n.pose for n in self.nodes}

    def without(self, *names: str) -> "SceneGraph":
        """The graph minus the nodes `names` (what the policy sees: never the carried object, which is
        the agent itself); every other field is kept."""
        return replace(self, nodes=tuple(n for n in self.nodes if n.name not in names))


def graph_from_poses(catalogue, poses: Dict[str, Pose], source: str, step: int = 0) -> SceneGraph:
    """A fresh, fully confident graph of the catalogue objects in `poses` (others: missing)."""
    nodes = tuple(ObjectNode(object_id=i, name=o.name, pose=poses[o.name], radius=float(o.radius), confidence=1.0,
                             cameras=(), fresh=True)
                  for i, o in enumerate(catalogue.objects) if o.name in poses)
    return SceneGraph(nodes=nodes, source=source, step=step,
                      missing=tuple(n for n in catalogue.names() if n not in poses))
