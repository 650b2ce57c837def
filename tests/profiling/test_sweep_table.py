"""profiling.sweep_table's interpolation: the blend table's Catmull-Rom rule on node pixels, in NumPy."""

import numpy as np

from profiling.sweep_table import catmull_rom


def test_catmull_rom_with_extrapolated_ends_reproduces_a_line(rng):
    """Pixels moving along a line, linearly in the candidates' inverse distance: every candidate exactly, from
    any number of nodes (the ends extrapolated); repeating the end nodes instead bends the end intervals;
    with as many nodes as candidates the table gives the nodes themselves (to rounding)."""
    n = 32
    start, step = rng.uniform(0, 1000, (5, 2)), rng.uniform(-30, 30, (5, 2))
    line = start + np.arange(n)[:, None, None] / (n - 1) * step * (n - 1)  # (n, 5, 2)
    for k in (4, 8, 11, 16):
        nodes = start + np.linspace(0, 1, k)[:, None, None] * step * (n - 1)
        got, ok = catmull_rom(nodes, n)
        assert ok.all()
        np.testing.assert_allclose(got, line, atol=1e-9)
        bent, _ = catmull_rom(nodes, n, repeat_ends=True)
        assert np.abs(bent - line).max() > 1e-3 * np.abs(step).max()
    same, ok = catmull_rom(line, n)
    assert ok.all()
    np.testing.assert_allclose(same, line, rtol=0, atol=1e-9)


def test_catmull_rom_needs_both_bracketing_nodes():
    """A candidate between two nodes is given only where both are seen (NaN: not seen); an unseen outer node is
    extrapolated from the inner two."""
    n, k = 15, 8
    nodes = np.stack([np.linspace(0, 70, k), np.linspace(5, 12, k)], -1)[:, None, :].repeat(3, axis=1)
    nodes[3, 0] = np.nan  # cell 0: node 3 unseen
    nodes[0, 1] = np.nan  # cell 1: the first node unseen
    got, ok = catmull_rom(nodes, n)
    s = np.arange(n) * (k - 1) / (n - 1)
    i1 = np.minimum(s.astype(int), k - 2)
    assert (ok[:, 0] == ~((i1 == 3) | (i1 + 1 == 3))).all()
    assert (ok[:, 1] == (i1 != 0)).all()
    assert ok[:, 2].all()
    np.testing.assert_allclose(got[ok[:, 1], 1], got[ok[:, 1], 2], atol=1e-9)  # the line continues past it
    assert np.isnan(got[~ok]).all()


def test_report_writes_the_table_beside_its_json(tmp_path, capsys):
    """profiling.report: the rows as a Markdown table (integers and text as they are, other numbers to four
    digits), the JSON with the setting and the rows, and its .md twin."""
    import json

    import numpy as np

    from profiling import report

    rows = [dict(name="a", count=3, err=np.float32(0.0123456)), dict(name="b", count=10, err=2.0)]
    table = report.markdown_table(rows, ["name", "count", "err"])
    assert table.splitlines() == ["| name | count | err |", "|---|---|---|", "| a | 3 | 0.01235 |", "| b | 10 | 2 |"]
    out = tmp_path / "sub" / "r.json"
    report.write(out, "Title", {"k": 1}, {"rows": [dict(name="a")]}, table)
    assert json.loads(out.read_text()) == {"setting": {"k": 1}, "rows": [{"name": "a"}]}
    assert out.with_suffix(".md").read_text() == f"# Title\n\n{json.dumps({'k': 1})}\n\n{table}\n"
    assert table in capsys.readouterr().out
