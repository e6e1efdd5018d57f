"""Fuzzing the boundary (issue 16): every reader and every numeric option either accepts its input, with values
that are finite and in range, or raises the project's own error with one line naming the file, line, key or flag.

CI runs a fixed-seed subset (``derandomize``, no example database). The nightly-size run is

    GYROID_FUZZ_EXAMPLES=100000 .venv/bin/python -m pytest tests/test_fuzz.py -k csv -p no:cacheprovider

and its last result is in tests/FUZZ.md.
"""

import json
import os
import shlex
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gyroid.errors import GyroidError, InputError
from gyroid.io import parse_log, read_fit, read_lut, read_noise, read_priors_toml

N = int(os.environ.get("GYROID_FUZZ_EXAMPLES", "0"))
FAST = settings(max_examples=N or 80, derandomize=True, database=None, deadline=None,
                suppress_health_check=list(HealthCheck))

HEADER = "time_s,theta_deg,table_rate_dps,temperature_c,z_x,z_y"
GOOD = HEADER + "\n" + "".join(f"{0.02 * i:.2f},{9 * (i // 4)},{60 if i % 2 else -60},25.0,{0.1 + 1e-3 * i:.4f},"
                               f"{-0.2 + 1e-3 * i:.4f}\n" for i in range(16))
TOKENS = ["\r", "\n", "\r\n", "\t", " ", ",", '"', "'", "nan", "inf", "-inf", "-", "+", "e", "e999", "1e300",
          "9" * 401, "\x00", "\ufeff", ";", "|", "#", "0x1F", "1_000", "١", "NaN", "None", "", ".", "..", "1e-400"]

mutation = st.one_of(
    st.tuples(st.just("insert"), st.integers(0, 10_000), st.sampled_from(TOKENS)),
    st.tuples(st.just("bytes"), st.integers(0, 10_000), st.binary(min_size=1, max_size=8)),
    st.tuples(st.just("delete"), st.integers(0, 10_000), st.integers(1, 40)),
    st.tuples(st.just("line"), st.integers(0, 40), st.sampled_from(["dup", "drop", "swap", "blank", "truncate"])),
    st.tuples(st.just("endings"), st.sampled_from(["\r\n", "\r", "\n\n"]), st.just(0)),
    st.tuples(st.just("header"), st.integers(0, 5), st.sampled_from([" ", "\t", "  x", "X", "", "\u00a0"])),
)


def mutate(text: str, ops) -> bytes:
    raw = text.encode()
    for kind, a, b in ops:
        if kind == "insert":
            i = a % (len(raw) + 1)
            raw = raw[:i] + b.encode() + raw[i:]
        elif kind == "bytes":
            i = a % (len(raw) + 1)
            raw = raw[:i] + b + raw[i + len(b):]
        elif kind == "delete":
            i = a % (len(raw) + 1)
            raw = raw[:i] + raw[i + b:]
        elif kind == "line":
            lines = raw.split(b"\n")
            i = a % len(lines)
            if b == "dup":
                lines.insert(i, lines[i])
            elif b == "drop":
                lines.pop(i)
            elif b == "swap" and i + 1 < len(lines):
                lines[i], lines[i + 1] = lines[i + 1], lines[i]
            elif b == "blank":
                lines.insert(i, b"")
            elif b == "truncate":
                lines[i] = lines[i][: len(lines[i]) // 2]
            raw = b"\n".join(lines)
        elif kind == "endings":
            raw = raw.replace(b"\n", a.encode())
        elif kind == "header":
            head, sep, rest = raw.partition(b"\n")
            names = head.split(b",")
            i = a % len(names)
            names[i] = names[i] + b.encode()
            raw = b",".join(names) + sep + rest
    return raw


def accepted_or_refused(raw: bytes, name="f.csv"):
    """The reader's contract on one text: finite columns of equal length and increasing time, or `InputError`
    whose message starts with the file name."""
    try:
        cols = parse_log(raw, name)
    except InputError as err:
        msg = str(err)
        assert msg.startswith(name) and "\n" not in msg and "Traceback" not in msg, msg
        return False
    n = {len(v) for v in cols.values()}
    assert len(n) == 1 and n.pop() > 0
    for v in cols.values():
        assert v.dtype == np.float64 and np.all(np.isfinite(v))
    assert np.all(np.diff(cols["time_s"]) > 0)
    return True


def test_the_unmutated_log_is_accepted():
    assert accepted_or_refused(GOOD.encode())


@FAST
@given(st.lists(mutation, min_size=1, max_size=6))
def test_csv_mutated_logs(ops):
    accepted_or_refused(mutate(GOOD, ops))


@FAST
@given(st.binary(max_size=300))
def test_csv_random_bytes(raw):
    accepted_or_refused(raw)


@FAST
@given(st.lists(st.lists(st.sampled_from(TOKENS + ["0", "1", "25", "60", "-60", "1.5"]), min_size=1, max_size=8),
                min_size=1, max_size=6), st.sampled_from(["\n", "\r\n", "\r"]))
def test_csv_token_soup_under_a_valid_header(rows, ending):
    text = ending.join([HEADER, *(",".join(r) for r in rows)]) + ending
    accepted_or_refused(text.encode())


def chunked(raw: bytes, chunk: int, tmp: Path, name="f.csv"):
    """The streamed reader's verdict on one text, read `chunk` bytes at a time: its columns, or the error."""
    from gyroid.io import open_log

    path = tmp / name
    path.write_bytes(raw)
    try:
        parts = list(open_log(path, chunk_bytes=chunk).chunks())
    except InputError as err:
        msg = str(err)
        assert msg.startswith(str(path)) and "\n" not in msg and "Traceback" not in msg, msg
        return err
    return {c: np.concatenate([p[c] for p in parts]) for c in parts[0].columns} if parts else None


@FAST
@given(st.lists(mutation, min_size=1, max_size=6), st.sampled_from([7, 33, 64, 1000]))
def test_csv_streamed_in_chunks_reads_as_whole(tmp_path_factory, ops, chunk):
    """Any text read in chunks of a few bytes (a chunk boundary in every line) gives the whole-file reader's
    columns exactly, or is refused as the whole file is. Only a logging-glitch verdict may differ, as the
    glitch test is judged per chunk."""
    raw = mutate(GOOD, ops)
    try:
        whole = parse_log(raw, "f.csv")
    except InputError as err:
        whole = err
    part = chunked(raw, chunk, tmp_path_factory.mktemp("chunks"))
    if isinstance(whole, dict) and isinstance(part, dict):
        assert set(whole) == set(part) and all(np.array_equal(whole[c], part[c]) for c in whole)
    elif isinstance(whole, dict) or isinstance(part, dict):
        refusal = part if isinstance(whole, dict) else whole
        assert "logging glitch" in str(refusal), (str(refusal), chunk)


# --- JSON documents and TOML -----------------------------------------------------------------------------------

LEAVES = st.one_of(st.none(), st.booleans(), st.integers(-10**30, 10**30), st.floats(allow_nan=True),
                   st.text(max_size=5), st.just([]), st.just({}), st.just([1, 2]), st.just([[1.0]]))


def paths_of(doc, prefix=()):
    """Every key path of a JSON document (dicts and lists), leaves and inner nodes."""
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += paths_of(v, (*prefix, k))
    elif isinstance(doc, list) and len(doc) <= 8:
        for i, v in enumerate(doc):
            out += paths_of(v, (*prefix, i))
    return out


def edit(doc, path, value, delete):
    import copy

    doc = copy.deepcopy(doc)
    if not path:
        return value
    node = doc
    for k in path[:-1]:
        node = node[k]
    if delete and isinstance(node, dict):
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return doc


@pytest.fixture(scope="module")
def documents(tmp_path_factory):
    from gyroid.cli import main

    d = tmp_path_factory.mktemp("fuzzdocs")
    q = ["--quiet"]
    assert main(["synth", "turntable", "--out", str(d / "tt.csv"), "--seed", "5", "--sample-rate-hz", "40",
                 "--theta-step-deg", "9", *q]) == 0
    assert main(["fit", str(d / "tt.csv"), "--out", str(d / "fit"), "--latitude-deg", "50.45", "--no-plots", *q]) == 0
    assert main(["synth", "static", "--out", str(d / "st.csv"), "--duration-s", "60", "--sample-rate-hz", "50", *q]) == 0
    assert main(["noise", str(d / "st.csv"), "--model", str(d / "fit"), "--out", str(d / "noise"), "--no-plots", *q]) == 0
    T = np.arange(-40.0, 86.0, 5.0)
    lut = {"columns": {"temperature_c": T.tolist(), "theta_b_deg": (28 + 0.01 * T).tolist(),
                       "theta_mk_deg": (24 + 0.01 * T).tolist(), "scale_factor_per_dps": [0.02] * len(T),
                       "raw_bias_theta0_dps": [12.0] * len(T)}, "metadata": {}}
    return {"fit": json.loads((d / "fit" / "fit.json").read_text()), "lut": lut,
            "noise": json.loads((d / "noise" / "noise.json").read_text())}


READERS = {"fit": read_fit, "lut": read_lut, "noise": read_noise}


@pytest.mark.parametrize("kind", sorted(READERS))
def test_json_documents(documents, tmp_path, kind):
    doc = documents[kind]
    paths = paths_of(doc)
    path = tmp_path / f"{kind}.json"

    @FAST
    @given(st.lists(st.tuples(st.sampled_from(paths), LEAVES, st.booleans()), min_size=1, max_size=3))
    def check(edits):
        d = doc
        for p, value, delete in edits:
            try:
                d = edit(d, p, value, delete)
            except (KeyError, IndexError, TypeError):
                continue
        path.write_text(json.dumps(d))
        try:
            out = READERS[kind](path)
        except InputError as err:
            assert str(err).startswith(str(path)) and "\n" not in str(err), str(err)
            return
        if kind == "fit":
            assert all(np.isfinite(float(v)) for v in out.products(out.temperature_model.t_ref_c))

    check()


@FAST
@given(st.lists(st.sampled_from(["[priors]", "k = \"normal(0.6, 0.03)\"", "D_x = 1", "priors = [1,2]", "k = ",
                                 "d_xy = \"uniform(1, 0)\"", "[priors.k]", "x = \"flat\"", "k = \"fixed(nan)\"",
                                 "\"k\" = \"halfnormal(-1)\"", "[[priors]]", "\x00", "k = \"normal(1e999, 1)\""]),
                max_size=5))
def test_priors_toml(tmp_path_factory, lines):
    path = tmp_path_factory.getbasetemp() / "p.toml"
    path.write_text("\n".join(lines) + "\n")
    try:
        read_priors_toml(path)
    except InputError as err:
        assert str(err).startswith(str(path)) and "\n" not in str(err), str(err)


# --- numeric options -------------------------------------------------------------------------------------------

VALUES = st.one_of(st.sampled_from(["nan", "inf", "-inf", "1e300", "-1e300", "1e-300", "0", "-0", "-1", "1e999",
                                    "", "x", "1,2", "2,nan", "1:2:0", "0:1e9:1e-9", "5:1:1", "0x10", "1e5"]),
                   st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-10**20, 10**20).map(str))


def numeric_options():
    """(command words, flag) of every option with a value that is parsed by a type function."""
    from gyroid.cli.parser import build_parser

    out = []

    def walk(p, words):
        for a in p._actions:
            if a.__class__.__name__ == "_SubParsersAction":
                for name, sp in a.choices.items():
                    walk(sp, [*words, name])
            elif a.option_strings and a.type is not None and a.option_strings[0] != "--temperature-model":
                out.append((tuple(words), a.option_strings[0]))

    walk(build_parser(), [])
    return out


def test_every_numeric_option_is_checked():
    """No option takes a bare float or int: NaN, inf and 1e300 would pass those."""
    from gyroid.cli.parser import build_parser

    def walk(p):
        for a in p._actions:
            if a.__class__.__name__ == "_SubParsersAction":
                for sp in a.choices.values():
                    yield from walk(sp)
            elif a.option_strings:
                yield a

    bare = [a.option_strings[0] for a in walk(build_parser()) if a.type in (float, int)]
    assert not bare and len(numeric_options()) > 60


@FAST
@given(st.sampled_from(numeric_options()), VALUES)
def test_numeric_options(option, value):
    """Each value is parsed to finite numbers or refused with exit 2 and one line naming the flag."""
    import contextlib
    import io
    import math

    from gyroid.cli.parser import build_parser

    words, flag = option
    argv = [*words, "--out", "o", flag, value]
    if words[0] in ("fit", "mcmc", "lut", "noise", "kalman", "apply-lut"):
        argv.insert(len(words), "x.csv")
    for req in (("--model", "m"), ("--lut", "l"), ("--budget-s", "10"), ("--temperature-profile", "t")):
        if words[0] in {"--model": ("kalman", "zero-search", "schedule", "noise"), "--lut": ("apply-lut",),
                        "--budget-s": ("design",), "--temperature-profile": ("schedule",)}[req[0]] and flag != req[0] \
                and not (words[0] == "noise" and flag == "--scale-factors"):
            argv += list(req)
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            ns = build_parser().parse_args(argv)
    except SystemExit as done:
        msg = err.getvalue().strip()
        assert done.code == 2 and len(msg.splitlines()) == 1 and flag in msg, (shlex.join(argv), msg)
        return
    for v in vars(ns).values():
        for x in (v if isinstance(v, list) else [v]):
            if isinstance(x, float):
                assert math.isfinite(x), (shlex.join(argv), x)
    assert not isinstance(ns, GyroidError)
