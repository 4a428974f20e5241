"""The obstacle memories: the IOM encoders (ours and the paper's) and the grid map."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

import iomnav_sb3  # noqa: F401  (registers the envs)
from iomnav_sb3.policies.geometry import relative_iom
from iomnav_sb3.policies.grid_map import GridMapEncoder
from iomnav_sb3.policies.iom import EgocentricIOMEncoder, IOMEncoder


def test_iom_empty_rows_contribute_nothing(batch):
    th.manual_seed(0)
    iom, mask, pose = batch["iom"], batch["iom_mask"], batch["pose"]
    encoder, wider = IOMEncoder(iom.shape[1]), IOMEncoder(iom.shape[1] + 3)
    wider.load_state_dict(
        encoder.state_dict() | {"across_rows.weight": th.cat((encoder.across_rows.weight, th.randn(1, 3)), dim=1)}
    )
    padded = th.cat((iom, th.randn(iom.shape[0], 3, iom.shape[2])), dim=1)  # empty rows hold garbage
    padded_mask = th.cat((mask, th.zeros(mask.shape[0], 3)), dim=1)
    expected = encoder(iom, mask, pose)
    th.testing.assert_close(wider(padded, padded_mask, pose), expected)
    assert expected.abs().sum() > 0
    assert (encoder(iom, th.zeros_like(mask), pose) == 0).all()


def test_egocentric_iom_ignores_empty_rows_and_row_order(batch):
    th.manual_seed(0)
    encoder = EgocentricIOMEncoder()
    iom, mask, pose, heading, current = (batch[key] for key in EgocentricIOMEncoder.keys)
    expected = encoder(iom, mask, pose, heading, current)
    order = th.randperm(iom.shape[1])
    reordered = encoder(iom[:, order], mask[:, order], pose, heading, current[:, order])
    th.testing.assert_close(reordered, expected, rtol=1e-5, atol=1e-6)
    garbage = th.where(mask[..., None] > 0, iom, th.randn_like(iom))
    th.testing.assert_close(encoder(garbage, mask, pose, heading, current), expected)
    empty = th.zeros_like(mask)
    assert (encoder(iom, empty, pose, heading, empty) == 0).all()
    assert (mask.sum(1) > 1).any()  # some samples pool several rows


def rotated_world(iom: th.Tensor, pose: th.Tensor, steps: int) -> tuple[th.Tensor, th.Tensor]:
    """The same IOM and pose with the world turned ``steps`` x 45 degrees clockwise about the origin
    (only whole multiples of 90 degrees keep the positions on the grid); the agent's one-hot heading turns
    with it (``heading.roll(steps, -1)``)."""
    angle = steps * th.pi / 4
    sin, cos = np.sin(angle), np.cos(angle)

    def turn(xz: th.Tensor) -> th.Tensor:  # yaw measured from +z towards +x
        return th.stack((xz[..., 0] * cos + xz[..., 1] * sin, -xz[..., 0] * sin + xz[..., 1] * cos), -1)

    turned_iom = th.cat((iom[..., :8].roll(steps, dims=-1), turn(iom[..., 8:])), -1)
    turned_pose = th.cat((turn(pose[:, :2]), (pose[:, 2:3] + angle) % (2 * th.pi), pose[:, 3:]), -1)
    return turned_iom, turned_pose


@pytest.mark.parametrize("steps", [2, 4, 6])
def test_egocentric_iom_is_unchanged_by_turning_world_and_agent_together(batch, steps):
    th.manual_seed(0)
    encoder = EgocentricIOMEncoder()
    iom, mask, pose, heading, current = (batch[key] for key in EgocentricIOMEncoder.keys)
    turned_iom, turned_pose = rotated_world(iom, pose, steps)
    turned = encoder(turned_iom, mask, turned_pose, heading.roll(steps, -1), current)
    th.testing.assert_close(turned, encoder(iom, mask, pose, heading, current), rtol=1e-5, atol=1e-5)
    paper = IOMEncoder(iom.shape[1])  # the paper's world-frame codes change with the world
    assert not th.allclose(paper(turned_iom, mask, turned_pose), paper(iom, mask, pose))


def test_egocentric_iom_tells_blocked_ahead_from_free_ahead():
    """A scripted set: the agent at a cell whose code for its own heading is -1 (blocked) or +1 (free),
    every heading, with other rows around: the current-cell part of M_t separates the two exactly, and a
    rotation of the agent alone changes which code is ahead."""
    iom, mask, pose, headings, blocked = [], [], [], [], []
    for heading in range(8):
        for ahead in (-1.0, 1.0):
            table = th.zeros(14, 10)
            table[0, heading] = ahead  # the current cell, at the origin
            table[0, (heading + 3) % 8] = -ahead  # another heading with the opposite code
            table[1, 8:] = th.tensor([0.25, 0.0])
            table[1, heading] = -ahead  # a neighbour cell with the opposite code ahead
            iom.append(table)
            mask.append(th.tensor([1.0, 1.0] + [0.0] * 12))
            pose.append(th.tensor([0.0, 0.0, heading * th.pi / 4, 0.0]))
            headings.append(th.eye(8)[heading])
            blocked.append(ahead < 0)
    iom, mask, pose, blocked = th.stack(iom), th.stack(mask), th.stack(pose), th.tensor(blocked)
    heading, current = th.stack(headings), th.eye(14)[[0] * len(iom)]  # the current cell: row 0
    features = EgocentricIOMEncoder()(iom, mask, pose, heading, current)
    ahead_code = features[:, -8]  # the current cell's code 0: the heading the agent faces
    assert (ahead_code[blocked] == -1).all() and (ahead_code[~blocked] == 1).all()
    turned = pose.clone()
    turned[:, 2] += th.pi / 4  # one RotateRight: now code 0 is the next heading, which is unknown
    assert (EgocentricIOMEncoder()(iom, mask, turned, heading.roll(1, -1), current)[:, -8] == 0).all()
    assert (EgocentricIOMEncoder()(iom, mask, pose, heading, th.zeros_like(current))[:, -8:] == 0).all()


@pytest.mark.parametrize("encoder_class", [IOMEncoder, EgocentricIOMEncoder, GridMapEncoder])
def test_obstacle_memory_is_translation_invariant(batch, encoder_class):
    th.manual_seed(0)
    iom, mask, pose = batch["iom"], batch["iom_mask"], batch["pose"]
    encoder = {IOMEncoder: lambda: IOMEncoder(iom.shape[1])}.get(encoder_class, encoder_class)()
    offset = th.tensor([1.25, -0.75])
    moved_iom = iom.clone()
    moved_iom[..., 8:] += offset * mask.unsqueeze(-1)
    moved_pose = pose.clone()
    moved_pose[:, :2] += offset
    th.testing.assert_close(encoder.read({**batch, "iom": moved_iom, "pose": moved_pose}), encoder.read(batch))


def test_grid_map_marks_blocked_neighbour_cells():
    iom = th.zeros(1, 2, 10)
    iom[0, 0, 0] = -1.0  # heading 0 (+z) blocked at the start
    iom[0, 1, 2], iom[0, 1, 8] = 1.0, 0.25  # heading 2 (+x) passable at (0.25, 0)
    grid = GridMapEncoder(size=8).rasterise(iom, th.ones(1, 2), th.tensor([[0.25, 0.0, 0.0, 0.0]]))
    free, blocked = th.nonzero(grid[0, 0]).tolist(), th.nonzero(grid[0, 1]).tolist()
    assert sorted(free) == [[4, 3], [4, 4], [4, 5]]  # (row z, column x): start, agent, east of the agent
    assert blocked == [[5, 3]]


def test_relative_iom_offsets_only_the_positions(batch):
    iom, pose = batch["iom"], batch["pose"]
    expected = th.cat((iom[..., :8], iom[..., 8:] - pose[:, None, :2]), dim=-1)
    assert th.equal(relative_iom(iom, pose), expected)
