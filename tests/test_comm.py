"""Communication bits: the paper's formulas on hand-built neighbour sets."""

import torch

from iamappo.hierarchy import comm


def test_centralised_and_leader_follower_bits_per_step() -> None:
    ce = comm.centralized(8)
    assert (ce.up, ce.down) == (8 * 64 + 64, 8 * 1)
    lf = comm.leader_follower(8)
    assert (lf.up, lf.down) == (7 * 64, 7 * 1)
    ep = comm.per_episode(ce, 200)
    assert ep.total == (576 + 8) * 200
    assert ep.kilobytes().total == (576 + 8) * 200 / 8000


def test_decentralised_bits_from_neighbour_sets() -> None:
    # two steps of 3 agents: |xi| = (2, 1, 0) then (2, 2, 2); each broadcast costs 3 + 1 bits
    counts = torch.tensor([[2, 1, 0], [2, 2, 2]])
    bits = comm.decentralized(counts)
    assert bits.down.tolist() == [3 * 4, 6 * 4]
    assert bits.up.tolist() == [0, 0]
    custom = comm.decentralized(counts, comm.MessageSizes(sequence=5, instruction=2))
    assert custom.down.tolist() == [3 * 7, 6 * 7]


def test_table_iii_lists_ours_beside_the_paper() -> None:
    table = comm.table_iii(
        [("centralised", "CE/RAN-MAPPO", comm.per_episode(comm.centralized(8), 200))]
    )
    row = table.splitlines()[2]
    assert row.startswith("| centralised | 14.40 | 0.20 | 14.60 | CE/RAN-MAPPO | 11.70 | 1.44 |")
