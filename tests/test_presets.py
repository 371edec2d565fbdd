"""The one preset loader: base chains of any depth, deep merge, cycles, one message format for the four
kinds of presets (rigs, scenarios, training configs, reproduction plans)."""
import dataclasses

import pytest

from rimr.cli.reproduce import PLANS, ReproducePlan, load_plan
from rimr.models.config import ConfigError, preset_names
from rimr.models.stages import load_config
from rimr.simulator.errors import RimrError
from rimr.simulator.presets import PresetKind, build_dataclass, deep_merge, load
from rimr.simulator.radar.rig import RigError, load_rig, rig_presets
from rimr.simulator.scene.scenarios import ScenarioConfig, load_scenario, scenario_names


def test_deep_merge_merges_tables_and_replaces_the_rest():
    base = {"a": {"x": 1, "y": [1, 2]}, "b": 1}
    assert deep_merge(base, {"a": {"y": [3]}, "c": 2}) == {"a": {"x": 1, "y": [3]}, "b": 1, "c": 2}
    assert base == {"a": {"x": 1, "y": [1, 2]}, "b": 1}  # inputs are not changed


def test_a_base_chain_of_files_and_presets(tmp_path):
    (tmp_path / "sub").mkdir()
    # three links: a.toml -> sub/b.toml (relative to a.toml, not to the working folder) -> preset
    (tmp_path / "sub" / "b.toml").write_text('base = "3drimr-2snap"\n[camera]\nwidth = 64\nheight = 48\n')
    (tmp_path / "a.toml").write_text('base = "sub/b.toml"\n[camera]\nheight = 32\n[sar]\njitter_std_m = 1e-4\n')
    rig = load_rig(tmp_path / "a.toml")
    snap = load_rig("3drimr-2snap")
    assert (rig.camera.width, rig.camera.height, rig.sar.jitter_std_m) == (64, 32, 1e-4)
    assert rig.sar.horizontal_stops == snap.sar.horizontal_stops == 3  # the rest of [sar] is inherited
    assert rig.array.tdm_order == (0, 2)  # from 3drimr-2snap, whose own base is iwr6843isk
    assert rig.name == "custom" and snap.name == "3drimr-2snap"  # a name is never inherited


def test_a_circular_chain_is_refused(tmp_path):
    (tmp_path / "a.toml").write_text('base = "b.toml"\n')
    (tmp_path / "b.toml").write_text('base = "a.toml"\n')
    with pytest.raises(RigError, match=r"a.toml: circular 'base' chain .*a.toml -> .*b.toml -> .*a.toml"):
        load_rig(tmp_path / "a.toml")
    (tmp_path / "c.toml").write_text("base = 3\n")
    with pytest.raises(RimrError, match=r"c.toml: base must name a preset or a .toml file, got 3"):
        load_scenario(tmp_path / "c.toml")


def test_one_message_format_for_unknown_keys_and_presets(tmp_path):
    rig, scen, cfg, plan = (tmp_path / f"{n}.toml" for n in ("rig", "scen", "cfg", "plan"))
    rig.write_text('base = "iwr6843isk"\n[camera]\nbogus = 1\n')
    scen.write_text('base = "cars"\nbogus = 1\n')
    cfg.write_text('base = "stage1-cpu"\n[optim]\nbogus = 1\n')
    plan.write_text('base = "cars-smoke"\n[stage2]\nbogus = 1\n')
    cases = [(lambda: load_rig(rig), RigError, "camera"), (lambda: load_scenario(scen), RimrError, None),
             (lambda: load_config(cfg), ConfigError, "optim"),
             (lambda: build_dataclass(ReproducePlan, *load(PLANS, plan)), RimrError, "stage2")]
    for call, error, section in cases:
        with pytest.raises(error) as info:
            call()
        where = f" in [{section}]" if section else ""
        assert str(info.value).startswith(f"{tmp_path}/") and f": unknown key(s) ['bogus']{where} (known: " \
            in str(info.value), str(info.value)
    for call, listed in ((lambda: load_rig("nope"), "3drimr-2snap, 3drimr-sar, iwr6843isk"),
                         (lambda: load_scenario("nope"), "cars, free-space, lbox-lab"),
                         (lambda: load_config("nope"), "stage1-cpu, stage1-paper, stage2-cpu, stage2-paper"),
                         (lambda: load_plan("cars", "nope"), "cars-medium, cars-paper, cars-small, cars-smoke")):
        with pytest.raises(KeyError, match=f"preset '(cars-)?nope'; presets: {listed}"):
            call()


def test_a_scenario_file_without_a_base_starts_from_the_defaults(tmp_path):
    path = tmp_path / "bare-road.toml"
    path.write_text('ground_material = "concrete"\n')
    bare = load_scenario(path)
    assert bare == ScenarioConfig(name="bare-road", ground_material="concrete")
    assert bare.part_materials == {} and load_scenario("cars").part_materials["wheel"] == "rubber"


def test_every_shipped_preset_loads_and_kinds_do_not_mix(tmp_path):
    assert {r: load_rig(r).name for r in rig_presets()} == {r: r for r in rig_presets()}
    assert [load_scenario(s).name for s in scenario_names()] == scenario_names()
    assert {load_config(n).stage for n in preset_names()} == {"stage1", "stage2"}
    assert not any("reproduce" in n for n in preset_names())
    for experiment in ("cars", "lbox"):
        for scale in ("smoke", "small", "paper"):
            plan = load_plan(experiment, scale)
            assert plan.meshes == f"assets/{experiment}" and plan.stage1.config in ("cpu", "paper")
    # lbox-small inherits from cars-small all but the meshes, scenario and orientations
    cars, lbox = load_plan("cars", "small"), load_plan("lbox", "small")
    assert (lbox.stage1, lbox.stage2, lbox.quality) == (cars.stage1, cars.stage2, cars.quality)
    assert (lbox.scenario, lbox.orientations) == ("lbox-lab", 96)
    kind = PresetKind("thing", "rimr.simulator.radar")
    assert kind.names() == rig_presets()  # a kind is its folder


def test_plan_values_are_typed_and_checked(tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text('base = "cars-smoke"\norientations = "two"\n')
    with pytest.raises(RimrError, match=r"plan.toml: orientations must be an integer, got 'two'"):
        build_dataclass(ReproducePlan, *load(PLANS, plan))
    plan.write_text('base = "cars-smoke"\nsplit = "paper"\n')
    with pytest.raises(RimrError, match=r"plan.toml: give exactly one of split and test_fraction"):
        build_dataclass(ReproducePlan, *load(PLANS, plan))


def test_the_medium_car_plan_draws_random_yaws_and_keeps_an_even_grid_for_unseen_cars(tmp_path):
    """64 cars x 4 orientations spread at 0/90/180/270 would show each car one set of aspects in
    every orientation; the medium plan draws yaws at random, the unseen meshes keep 8 spread yaws."""
    from rimr.cli.reproduce import REPO_ROOT, _generate
    meshes = REPO_ROOT / "assets" / "cars"
    medium = load_plan("cars", "medium")
    config, args = _generate(medium, meshes, tmp_path / "d", 0, 1)
    assert medium.yaws == "random" and config.yaws == "random" and args[-2:] == ["--yaws", "random"]
    config, args = _generate(medium, meshes, tmp_path / "u", 0, 1, unseen=True)
    assert config.yaws == "spread" and "--yaws" not in args and config.orientations == 8
    for scale in ("smoke", "small"):  # their arguments, hence their step hashes, are as they were
        assert "--yaws" not in _generate(load_plan("cars", scale), meshes, tmp_path / scale, 0, 1)[1]
    with pytest.raises(RimrError, match="yaws: 'spread' or 'random'"):
        dataclasses.replace(medium, yaws="sideways")
