"""Model spec errors name the key, in `model show`, `inspect --model` and `fit --model`; `--mass` is checked."""

from __future__ import annotations

import pytest

from clitools import assert_bad_input, cli, leftovers
from corruptions import base4, case_dir  # noqa: F401 (fixtures)

SPEC_CASES = {
    "invalid TOML": ("[vehicle\nmass_kg = 1", "invalid TOML"),
    "unknown table": ("[engine]\npower = 1\n", r"unknown table \[engine\]"),
    "unknown key": ("[vehicle]\nmas_kg = 1500.0\n", r"\[vehicle\] mas_kg"),
    "unknown channel feature": ('[residual]\nfeatures = ["banana"]\n', r"\[residual\] features"),
    "unknown road term": ('[road]\nterms = ["c5"]\n', r"\[road\] terms"),
    "unknown grade mode": ('[grade]\nmode = "gps"\n', r"\[grade\] mode"),
    "table is a value": ("vehicle = 3\n", r"\[vehicle\] must be a table"),
    "wrong type: string for float": ('[vehicle]\nmass_kg = "heavy"\n', r"\[vehicle\] mass_kg"),
    "wrong type: int for bool": ("[drive]\nenabled = 1\n", r"\[drive\] enabled"),
    "wrong type: scalar for list": ("[drive]\ngears = 3\n", r"\[drive\] gears"),
    "wrong type: list item": ('[drive]\ngears = [1, "2"]\n', r"\[drive\] gears"),
    "negative mass": ("[vehicle]\nmass_kg = -5.0\n", r"\[vehicle\] mass_kg"),
    "infinite mass": ("[vehicle]\nmass_kg = inf\n", r"\[vehicle\] mass_kg"),
    "NaN mass": ("[vehicle]\nmass_kg = nan\n", r"\[vehicle\] mass_kg"),
    "absurd mass (1e300 kg)": ("[vehicle]\nmass_kg = 1e300\n", r"\[vehicle\] mass_kg"),
    "n_h = 0": ("[vehicle]\nn_h = 0\n", r"\[vehicle\] n_h"),
    "n_h = 10^8 (exhausts memory)": ("[vehicle]\nn_h = 100000000\n", r"\[vehicle\] n_h"),
    "sample time 0.1 s": ("[vehicle]\nsample_time_s = 0.1\n", r"\[vehicle\] sample_time_s"),
    "duplicate gears": ("[drive]\ngears = [1, 1]\n", r"\[drive\] gears"),
    "gear 99": ("[drive]\ngears = [1, 2, 99]\n", r"\[drive\] gears"),
    "drive input is the speed": ('[drive]\ninput = "vel"\n', r"\[drive\] input"),
    "brake input is the target": ('[brake]\ninput = "acc"\n', r"\[brake\] input"),
    "infinite smoothing": ("[grade]\nsmoothing_m = inf\n", r"\[grade\] smoothing_m"),
    "negative smoothing": ("[grade]\nsmoothing_m = -1.0\n", r"\[grade\] smoothing_m"),
    "infinite residual bound": ("[residual]\nbound_mps2 = inf\n", r"\[residual\] bound_mps2"),
    "hidden layer of 10^8 units": ("[residual]\nhidden = [100000000]\n", r"\[residual\] hidden"),
    "hidden layer of 0 units": ("[residual]\nhidden = [0]\n", r"\[residual\] hidden"),
    "velocity history 10^5": ("[residual]\nvelocity_history = 100000\n", r"\[residual\] velocity_history"),
    "activation relu": ('[residual]\nactivation = "relu"\n', r"\[residual\] activation"),
    "every channel disabled": ("[drive]\nenabled = false\n[road]\nenabled = false\n[brake]\nenabled = false\n"
                               "[grade]\nenabled = false\n", "every backbone channel"),
    "not UTF-8": (b"[vehicle]\nmass_kg = 1500.0 # \xff\n", "cannot read model file"),
}


@pytest.mark.parametrize("name", list(SPEC_CASES))
def test_model_spec_errors_name_the_key(name, case_dir, tmp_path, capsys):
    text, pattern = SPEC_CASES[name]
    spec = tmp_path / "model.toml"
    spec.write_bytes(text if isinstance(text, bytes) else text.encode())
    data = case_dir["clean"][0]
    for argv in (["model", "show", "--model", spec], ["inspect", data, "--model", spec],
                 ["fit", data, "--model", spec, "--out", tmp_path / "r", "--set", "blackbox=false"]):
        o = cli(argv, capsys)
        msg = assert_bad_input(o, spec, None, None, pattern)
        assert len(msg) < 400
    assert not (tmp_path / "r").exists() and leftovers(tmp_path) == []


def test_mass_option_is_checked(case_dir, tmp_path, capsys):
    for mass in ("0", "-1", "nan", "inf", "1e300"):
        o = cli(["fit", case_dir["clean"][0], "--mass", mass, "--out", tmp_path / "r"], capsys)
        assert o.rc == 2 and "mass" in o.err and len(o.err.strip().splitlines()) == 1, o.err
