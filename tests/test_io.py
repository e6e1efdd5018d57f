"""Bad-input catalogue: each malformed file gets one line `file:line: problem`, exit 2, no output."""

import numpy as np
import pytest

from gyroid.cli import main

HEADER = "time_s,theta_deg,table_rate_dps,temperature_c,z_x,z_y"


def good_rows(n=40):
    rows = []
    for i in range(n):
        th = 22.5 * (i // 10)
        rate = 60.0 if (i // 5) % 2 == 0 else -60.0
        rows.append(f"{i * 0.5:.3f},{th},{rate},25.0,{1.0 + 0.001 * (i % 3)},{0.5 - 0.001 * (i % 2)}")
    return rows


def text(rows, header=HEADER):
    return "\n".join([header, *rows]) + "\n"


def edit(i, field, value):
    rows = good_rows()
    parts = rows[i].split(",")
    parts[field] = value
    rows[i] = ",".join(parts)
    return text(rows)


CATALOGUE = [
    # (name, file content (str or bytes), expected line, words expected in the message)
    ("empty file", "", 1, "empty file"),
    ("header only", HEADER + "\n", 2, "no data rows"),
    ("missing column", text([",".join(r.split(",")[:5]) for r in good_rows()],
                            header="time_s,theta_deg,table_rate_dps,temperature_c,z_x"), 1, "missing column 'z_y'"),
    ("misnamed column", text(good_rows(), header=HEADER.replace("theta_deg", "theta")), 1, "misnamed"),
    ("semicolon delimiter", text([r.replace(",", ";") for r in good_rows()], header=HEADER.replace(",", ";")), 1,
     "wrong delimiter"),
    ("tab delimiter", text([r.replace(",", "\t") for r in good_rows()], header=HEADER.replace(",", "\t")), 1,
     "wrong delimiter"),
    ("text in numbers", edit(7, 4, "abc"), 9, "'abc' is not a number"),
    ("decimal comma", edit(3, 5, '"0,5"'), 5, "is not a number"),
    ("NaN value", edit(12, 5, "NaN"), 14, "NaN"),
    ("empty cell", edit(20, 2, ""), 22, "empty"),
    ("infinite value", edit(5, 4, "inf"), 7, "not finite"),
    ("true/false column", text([",".join(r.split(",")[:4] + ["True" if i % 2 else "False"] + r.split(",")[5:])
                                for i, r in enumerate(good_rows())]), 2, "true/false"),
    ("time goes backwards", edit(10, 0, "1.0"), 12, "goes backwards"),
    ("time repeats", edit(10, 0, "4.500"), 12, "repeats"),
    ("temperature below absolute zero", edit(15, 3, "-300"), 17, "absolute zero"),
    ("impossible table rate", edit(15, 2, "1e7"), 17, "impossible"),
    ("impossible wave angle", edit(15, 1, "5000"), 17, "impossible"),
    ("ragged row", text(good_rows()[:6] + [good_rows()[6] + ",7,8"] + good_rows()[7:]), 8, "fields"),
    # every row one field longer than the header: pandas would take the first fields as an index and shift
    # the named columns onto the wrong data
    ("an unnamed column in every row", text([f"{i}," + r for i, r in enumerate(good_rows())]), 2,
     "row has 7 fields, the header has 6"),
    ("a value beyond the header in every row", text([r + ",7" for r in good_rows()]), 2,
     "row has 7 fields, the header has 6"),
    ("a delimiter ending every row", text([r + "," for r in good_rows()]), 2, "row has 7 fields, the header has 6"),
    ("blank line inside", text(good_rows()[:6] + [""] + good_rows()[6:]), 8, "empty line"),
    ("duplicate column", text([r + ",1" for r in good_rows()], header=HEADER + ",z_x"), 1, "duplicate column"),
    ("binary file", b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe", 1, "not UTF-8"),
]


@pytest.mark.parametrize("name,content,line,words", CATALOGUE, ids=[c[0] for c in CATALOGUE])
def test_bad_input(tmp_path, capsys, name, content, line, words):
    path = tmp_path / "bad.csv"
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    out = tmp_path / "out"
    code = main(["fit", str(path), "--out", str(out), "--quiet", "--no-plots", "--no-earth-rate"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith(f"{path}:{line}: "), err
    assert words in err, err
    assert not out.exists()
    assert list(tmp_path.iterdir()) == [path]  # nothing half-written anywhere


def test_missing_file(tmp_path, capsys):
    code = main(["fit", str(tmp_path / "nope.csv"), "--out", str(tmp_path / "o"), "--quiet", "--no-earth-rate"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith(f"{tmp_path / 'nope.csv'}: cannot read file")


def test_error_names_the_second_file(tmp_path, capsys):
    good, bad = tmp_path / "a.csv", tmp_path / "b.csv"
    good.write_text(text(good_rows()))
    bad.write_text(edit(2, 4, "x1"))
    code = main(["fit", str(good), str(bad), "--out", str(tmp_path / "o"), "--quiet", "--no-earth-rate"])
    assert code == 2 and capsys.readouterr().err.startswith(f"{bad}:4: ")


def test_unusable_plan_is_exit_2(tmp_path, capsys):
    rows = [f"{i * 0.5},10,60,25,{1 + 0.001 * (i % 3)},{0.5 + 0.001 * (i % 2)}" for i in range(40)]
    path = tmp_path / "one_plateau.csv"
    path.write_text(text(rows))
    code = main(["fit", str(path), "--out", str(tmp_path / "o"), "--quiet", "--no-plots", "--no-earth-rate"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith(f"{path}: ") and "cannot identify" in err


def test_extra_columns_are_ignored_and_files_concatenate(tmp_path):
    from gyroid.io import read_log

    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    a.write_text(text([r + ",hello" for r in good_rows()], header=HEADER + ",note"))
    b.write_text(text(good_rows()[:10]))
    log = read_log([a, b])
    assert len(log) == 50
    assert list(log.line[:2]) == [2, 3] and log.line[40] == 2 and log.file_index[40] == 1
    np.testing.assert_array_equal(log["z_x"][:3], [1.0, 1.001, 1.002])


def test_bad_cli_options_exit_2(tmp_path, capsys):
    assert main(["fit", "x.csv", "--out", "o", "--fix", "q=1"]) == 2
    err = capsys.readouterr().err
    assert "unknown parameter" in err and len(err.strip().splitlines()) == 1
    assert main(["fit", "x.csv", "--out", "o", "--latitude-deg", "95"]) == 2

