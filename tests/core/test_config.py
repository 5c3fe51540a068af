from dataclasses import dataclass, field

import pytest

from lorna_geo.config import LornaConfig, load_config
from lorna_geo.core import config as cfg
from lorna_geo.core.errors import ConfigError
from lorna_geo.core.lander import Lander, load_lander


@dataclass(frozen=True)
class Inner:
    n: int = 3
    scale: float = 1.0
    name: str = "x"
    pair: tuple[float, float] = (0.0, 1.0)
    flag: bool = False


@dataclass(frozen=True)
class Outer:
    inner: Inner = field(default_factory=Inner)
    mode: str | None = None


def test_yaml_and_toml_are_read_strictly(tmp_path):
    (tmp_path / "c.yaml").write_text("inner:\n  n: 5\n  scale: 2\n  pair: [1, 2]\n")
    c = cfg.load(Outer, tmp_path / "c.yaml")
    assert c.inner == Inner(n=5, scale=2.0, pair=(1.0, 2.0))
    (tmp_path / "c.toml").write_text("[inner]\nname = 'y'\nflag = true\n")
    assert cfg.load(Outer, tmp_path / "c.toml").inner.name == "y"


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("inner:\n  nn: 5\n", "inner.nn"),
        ("inner:\n  n: 'five'\n", "inner.n"),
        ("inner:\n  n: 2.5\n", "inner.n"),
        ("inner:\n  flag: 1\n", "inner.flag"),
        ("inner:\n  pair: [1, 2, 3]\n", "inner.pair"),
        ("inner: 3\n", "inner"),
        ("extra: 1\n", "extra"),
    ],
)
def test_unknown_keys_and_wrong_types_name_the_key_path(tmp_path, text, key):
    (tmp_path / "c.yaml").write_text(text)
    with pytest.raises(ConfigError) as e:
        cfg.load(Outer, tmp_path / "c.yaml")
    assert e.value.key == key
    assert f"'{key}'" in str(e.value)


def test_composed_config_round_trips(tmp_path):
    c = load_config()
    assert isinstance(c, LornaConfig)
    cfg.save(c, tmp_path / "config.yaml")
    assert load_config(tmp_path / "config.yaml") == c
    with pytest.raises(ConfigError, match="'sim.nonexistent_key'"):
        load_config(overrides={"sim": {"nonexistent_key": 1}})


def test_lander_presets():
    assert load_lander("default") == Lander()
    jpl = load_lander("jpl2015")
    assert jpl.footprint_diameter_m == pytest.approx(3.4) and jpl.max_roughness_m == 0.39
    with pytest.raises(ConfigError, match="unknown lander"):
        load_lander("nope")
