"""Fault 6 of issue 13: conflicting duplicate rows were accepted (the later row won)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "readers"))
import reader_fixtures as F  # noqa: E402

from rmp.data.readers import ReaderError  # noqa: E402
from rmp.data.readers import argoverse1 as av1  # noqa: E402
from rmp.data.readers import argoverse2 as av2  # noqa: E402
from rmp.data.readers.base import unique_cells  # noqa: E402


def test_6_unique_cells_drops_exact_repeats_and_names_conflicts():
    agent, step = np.array([0, 0, 1, 0]), np.array([3, 4, 3, 3])
    values = np.array([[1.0, 2.0], [1.5, 2.0], [9.0, 9.0], [1.0, 2.0]])
    assert unique_cells(agent, step, values, "f.csv", ["a", "b"]).tolist() == [True, True, True, False]
    values[3] = [51.0, 2.0]  # the 50 m jump of the report
    with pytest.raises(ReaderError, match=r"f.csv: line 2 and line 5: two different rows for track 'a' at step 3"):
        unique_cells(agent, step, values, "f.csv", ["a", "b"], lambda row: f"line {row + 2}")


def test_6_argoverse1_rejects_a_conflicting_duplicate_row_and_keeps_identical_ones(tmp_path):
    root = F.write_av1_dataset(tmp_path, count=1)
    path = root / "train" / "data" / "1.csv"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines + [lines[5]]) + "\n")  # the same row twice: read as once
    assert av1.read_sequence(path, root / "map_files").num_agents > 0
    fields = lines[5].split(",")
    header = lines[0].split(",")
    fields[header.index("X")] = str(float(fields[header.index("X")]) + 50.0)
    path.write_text("\n".join(lines + [",".join(fields)]) + "\n")
    with pytest.raises(ReaderError, match=r"1.csv: line 6 and line \d+: two different rows"):
        av1.read_sequence(path, root / "map_files")


def test_6_argoverse2_rejects_a_conflicting_duplicate_row(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = F.write_av2_scenario(tmp_path, "s1")
    table = pq.read_table(path)
    row = table.slice(3, 1).to_pydict()
    row["position_x"] = [row["position_x"][0] + 50.0]
    pq.write_table(pa.concat_tables([table, pa.table(row, schema=table.schema)]), path)
    with pytest.raises(ReaderError, match="two different rows for track"):
        av2.read_scenario(path)
