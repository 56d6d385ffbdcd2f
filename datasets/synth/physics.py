"""Objects dropped onto a table and settled with a rigid-body simulation (pybullet).

Each object collides as the convex hull of its mesh, simplified to within 2 mm (the
simulation's cost grows with the hull's vertices); the table is the plane z = 0 (world
frame, metres, z up). The simulation runs headless (DIRECT), in a fresh physics client per
call, with a fixed time step and a bounded, state-determined number of steps, so the same
inputs give the same bytes in every process (for one pybullet version).
"""

import ctypes
import os
import sys
from contextlib import contextmanager
from functools import lru_cache

import numpy as np
from scipy.spatial.transform import Rotation

from kpgen.errors import InputError
from kpgen.geometry import to_homogeneous
from kpgen.keypoints.fps import farthest_point_sampling

TIME_STEP_S = 1.0 / 120.0
POUR_S = 1.0  # simulated time at most per object poured
CHECK_S = 0.1  # between two tests for rest
DROP_GAP_M = 0.01
REST_LINEAR_M_S = 2e-3
REST_ANGULAR_RAD_S = 2e-2
DENSITY_KG_M3 = 600.0
FRICTION = 0.7
FELL_BELOW_M = -0.05
HULL_TOLERANCE_M = 0.002  # collision hulls are simplified to within this


def _pybullet():
    """The pybullet module, imported without the build-time line its C code prints on
    import (on stderr today, on stdout in older versions), which would mix into kpgen's output."""
    try:
        if "pybullet" in sys.modules:
            import pybullet
        else:
            with _c_output_dropped((1, 2)):
                import pybullet
    except ImportError:
        raise InputError("placement 'physics' needs pybullet (pip install pybullet)") from None
    return pybullet


@contextmanager
def _c_output_dropped(fds: tuple):
    """Send file descriptors ``fds`` (1 stdout, 2 stderr) to /dev/null meanwhile: what C
    code prints there is dropped, including what its stdio buffer still holds at the end."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(fd) for fd in fds]
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in fds:
            os.dup2(null, fd)
        yield
    finally:
        ctypes.CDLL(None).fflush(None)
        for fd, copy in zip(fds, saved):
            os.dup2(copy, fd)
            os.close(copy)
        os.close(null)


def hull_points(vertices: np.ndarray) -> np.ndarray:
    """(H,3) float64 metres: the vertices of the convex hull of (V,3) ``vertices``."""
    from scipy.spatial import ConvexHull

    return np.asarray(vertices, dtype=float)[ConvexHull(vertices).vertices]


@lru_cache(maxsize=256)
def collision_hull(model, tolerance_m: float = HULL_TOLERANCE_M) -> tuple:
    """(points (P,3) in the body frame, centroid (3,), volume m^3) of ``model``, computed once
    per model: the body frame sits at the centroid of the solid convex hull, whose volume
    gives the mass; ``points`` are the fewest of the hull's vertices whose own hull is within
    ``tolerance_m`` of it (0: all of them). A simulation step costs time in proportion to
    them: the LM-O meshes' hulls have 1700-2400 vertices, about 130 of them are within 2 mm."""
    points = hull_points(model.vertices)
    centroid, volume = _hull_centroid_and_volume(points)
    return _fewer_points(points, tolerance_m) - centroid, centroid, volume


def _fewer_points(points: np.ndarray, tolerance: float) -> np.ndarray:
    """The fewest of (H,3) hull ``points`` (32, 64, 128, ... chosen by farthest point
    sampling) whose hull leaves none of them more than ``tolerance`` (m) outside a facet."""
    from scipy.spatial import ConvexHull

    count = 32
    while count < len(points):
        chosen = points[farthest_point_sampling(points, count)]
        facets = ConvexHull(chosen).equations
        if (points @ facets[:, :3].T + facets[:, 3]).max() <= tolerance:
            return chosen
        count *= 2
    return points


def _hull_centroid_and_volume(points: np.ndarray) -> tuple:
    """(centroid (3,), volume m^3) of the solid convex hull of (H,3) ``points``."""
    from scipy.spatial import ConvexHull

    hull = ConvexHull(points)
    inner = points.mean(axis=0)
    tetra = points[hull.simplices] - inner  # (F,3,3): one tetrahedron per face, apex ``inner``
    volumes = np.abs(np.einsum("ij,ij->i", tetra[:, 0], np.cross(tetra[:, 1], tetra[:, 2]))) / 6.0
    centroids = inner + tetra.sum(axis=1) / 4.0
    return (volumes[:, None] * centroids).sum(axis=0) / volumes.sum(), float(volumes.sum())


def settle(models: list, poses: list, time_step_s: float = TIME_STEP_S, hull_tolerance_m: float = HULL_TOLERANCE_M
           ) -> list:
    """Pour ``models`` onto the table z = 0, one after the other, and let them come to rest.

    ``models``: objects with ``vertices`` (V,3) metres in their own frame; ``poses``: (4,4)
    object-to-world start transforms (orientation and x, y). Each object is let go, at rest,
    `DROP_GAP_M` above whatever already lies under its bounding box (so none falls far and
    the pile stays where it is poured), and the scene runs until it is still, `POUR_S` at
    most. Each collides as its `collision_hull` within ``hull_tolerance_m``; steps of
    ``time_step_s``. Returns the settled (4,4) object-to-world poses, None for an object
    that fell off the table.
    """
    p = _pybullet()
    client = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, -9.81, physicsClientId=client)
        p.setPhysicsEngineParameter(fixedTimeStep=time_step_s, numSubSteps=1, deterministicOverlappingPairs=1,
                                    physicsClientId=client)
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client)
        table = p.createMultiBody(0, plane, physicsClientId=client)
        p.changeDynamics(table, -1, lateralFriction=FRICTION, physicsClientId=client)
        bodies, offsets = [], []
        for model, pose in zip(models, poses):
            points, centroid, volume = collision_hull(model, hull_tolerance_m)
            shape = p.createCollisionShape(p.GEOM_MESH, vertices=points.tolist(), physicsClientId=client)
            start = np.asarray(pose, dtype=float)
            turned = (points + centroid) @ start[:3, :3].T
            low, high = turned.min(axis=0) + start[:3, 3], turned.max(axis=0) + start[:3, 3]
            floor = _top_under(p, client, bodies, low[:2], high[:2])
            lift = floor + DROP_GAP_M - low[2]
            body = p.createMultiBody(DENSITY_KG_M3 * volume, shape,
                                     basePosition=(start[:3, :3] @ centroid + start[:3, 3] + [0, 0, lift]).tolist(),
                                     baseOrientation=Rotation.from_matrix(start[:3, :3]).as_quat().tolist(),
                                     physicsClientId=client)
            p.changeDynamics(body, -1, lateralFriction=FRICTION, rollingFriction=1e-4, spinningFriction=1e-4,
                             linearDamping=0.05, angularDamping=0.2, physicsClientId=client)
            bodies.append(body)
            offsets.append(centroid)
            _run_until_rest(p, client, bodies, time_step_s)
        settled = []
        for body, centroid in zip(bodies, offsets):
            position, quaternion = p.getBasePositionAndOrientation(body, physicsClientId=client)
            R = Rotation.from_quat(quaternion).as_matrix()
            pose = to_homogeneous(R, np.asarray(position) - R @ centroid)
            settled.append(pose if position[2] > FELL_BELOW_M else None)
        return settled
    finally:
        p.disconnect(physicsClientId=client)


def _top_under(p, client, bodies: list, low: np.ndarray, high: np.ndarray) -> float:
    """The highest z (m) of the bounding boxes of ``bodies`` that overlap the x, y box
    ``low``-``high`` (2,) metres; 0 (the table) when none does."""
    top = 0.0
    for body in bodies:
        box_low, box_high = (np.asarray(c) for c in p.getAABB(body, physicsClientId=client))
        if (box_low[:2] < high).all() and (box_high[:2] > low).all():
            top = max(top, float(box_high[2]))
    return top


def _run_until_rest(p, client, bodies: list, time_step_s: float):
    """Step until every body is at rest (tested every `CHECK_S`) or for `POUR_S`."""
    check = max(1, round(CHECK_S / time_step_s))
    for step in range(1, round(POUR_S / time_step_s) + 1):
        p.stepSimulation(physicsClientId=client)
        if step % check:
            continue
        speeds = [p.getBaseVelocity(b, physicsClientId=client) for b in bodies]
        if all(np.linalg.norm(v) < REST_LINEAR_M_S and np.linalg.norm(w) < REST_ANGULAR_RAD_S for v, w in speeds):
            return


def drop_poses(models: list, rotations: list, spots: np.ndarray) -> list:
    """(4,4) start poses for `settle`: object i turned by ``rotations[i]`` (3,3), its
    bounding-box centre over ``spots[i]`` (2,) metres (`settle` chooses the height)."""
    return [to_homogeneous(R, np.array([*spot, 0.0]) - R @ model.center)
            for model, R, spot in zip(models, rotations, spots)]
