"""The pipeline spec: what each stage runs in, how often, reading and writing what; refused when it cannot run."""

from __future__ import annotations

import dataclasses

import pytest

from gazetable.core.types import FrameSet
from gazetable.service.attention import MapStage, ObjectsStage
from gazetable.service.attention.saliency_stage import SaliencyStage
from gazetable.service.pipeline_spec import (ANALYSIS, MAPPING, PERCEPTION, PipelineSpec, SpecError, StageSpec,
                                             table_stages)
from gazetable.service.stage import FrameContext


class Stub:
    """A stage that does nothing (the spec is about declarations, not work)."""

    def __init__(self, name: str) -> None:
        self.name = name

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        pass

    def close(self) -> None:
        pass


def _table(**kw: object) -> list[StageSpec]:
    names = ("face", "selector", "gaze", "objects", "map", "saliency", "map_labels", "attention", "episodes")
    stages = {n: Stub(n) for n in names}
    stages["objects"], stages["map"], stages["saliency"] = ObjectsStage(), MapStage(), SaliencyStage()
    return table_stages(face=stages["face"], selector=stages["selector"], gaze=stages["gaze"],
                        objects=stages["objects"], map_=stages["map"], saliency=stages["saliency"],
                        map_labels=stages["map_labels"], attention=stages["attention"], episodes=stages["episodes"],
                        **kw)


def test_the_table_spec_runs_and_sets_the_periods_it_declares():
    stages = _table(heavy_period_s=0.25)
    spec = PipelineSpec(tuple(stages))
    assert spec.threads == (PERCEPTION, ANALYSIS, MAPPING)
    assert [s.name for s in spec.stages_in(PERCEPTION)] == ["face", "selector"]
    assert [s.name for s in spec.stages_in(MAPPING)] == ["objects", "map", "saliency", "map_labels"]
    assert [s.name for s in spec.stages_in(ANALYSIS)] == ["gaze", "attention", "episodes"]
    assert spec.snapshot_point() == 1  # the map snapshot is applied after gaze, before attention
    assert spec.mapping_inputs() == ("gaze",)  # the map keeps the child's head out
    objects, map_ = stages[3].stage, stages[4].stage
    assert objects.period_s == map_.period_s == 0.25
    assert "objects: mapping, every 0.25 s; reads -; writes objects" in spec.describe()
    inline = spec.with_thread(MAPPING, ANALYSIS)  # the benchmarks' baseline: one spec more
    assert inline.threads == (PERCEPTION, ANALYSIS) and len(inline.stages_in(ANALYSIS)) == 7


def test_a_field_read_that_no_stage_writes_is_refused_naming_both():
    stages = [s for s in _table() if s.name != "map_labels"]
    stages[-2] = dataclasses.replace(stages[-2], reads=("gaze", "objects", "map_labels"))
    with pytest.raises(SpecError, match="stage attention reads map_labels, which no stage writes"):
        PipelineSpec(tuple(stages))


def test_two_writers_of_one_field_are_refused_naming_both():
    stages = [*_table(), StageSpec(Stub("twin_gaze"), ANALYSIS, writes=("gaze", "objects"))]
    with pytest.raises(SpecError) as err:
        PipelineSpec(tuple(stages))
    assert "field gaze is written by two stages: gaze and twin_gaze" in str(err.value)
    assert "field objects is written by two stages: objects and twin_gaze" in str(err.value)


def test_a_period_of_zero_is_refused_naming_the_stage():
    stages = _table()
    stages[3] = dataclasses.replace(stages[3], period_s=0.0)
    with pytest.raises(SpecError, match="stage objects: period_s must be > 0"):
        PipelineSpec(tuple(stages))
    with pytest.raises(SpecError, match="stage gaze: it has no period to set"):
        PipelineSpec((StageSpec(Stub("gaze"), ANALYSIS, writes=("gaze",), period_s=0.2),))


def test_reads_before_the_write_and_mapping_writes_it_cannot_publish_are_refused():
    late = (StageSpec(Stub("selector"), PERCEPTION, reads=("gaze",)), StageSpec(Stub("gaze"), ANALYSIS, writes=("gaze",)))
    with pytest.raises(SpecError, match=r"stage selector \(perception\) reads gaze before stage gaze \(analysis\)"):
        PipelineSpec(late)
    with pytest.raises(SpecError, match="stage episodes: in the mapping thread it may write only objects"):
        PipelineSpec((StageSpec(Stub("episodes"), MAPPING, writes=("episodes",)),))
    with pytest.raises(SpecError, match="unknown context field"):
        PipelineSpec((StageSpec(Stub("x"), ANALYSIS, reads=("extras",)),))  # type: ignore[arg-type]
    with pytest.raises(SpecError, match="two stages are named x"):
        PipelineSpec((StageSpec(Stub("x"), ANALYSIS), StageSpec(Stub("x"), ANALYSIS)))
    with pytest.raises(SpecError, match="thread 'bus'"):
        PipelineSpec((StageSpec(Stub("x"), "bus"),))  # type: ignore[arg-type]


def test_the_mapping_thread_fed_before_attention_cannot_read_what_attention_writes():
    stages = [*_table(), StageSpec(Stub("late_map"), MAPPING, reads=("attention",), writes=("saliency",))]
    stages = [s for s in stages if s.name != "saliency"]
    PipelineSpec(tuple(stages))  # fed after the analysis stages: attention is in
    with pytest.raises(SpecError, match=r"stage late_map \(mapping\) reads attention before stage attention"):
        PipelineSpec(tuple(stages), map_after_analysis=False)
