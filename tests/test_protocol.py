"""The worker protocol's messages (core/worker/protocol.py): every kind reads back as it was written,
a bad line is refused in one sentence, and the stages keep their wire spellings and labels."""

import dataclasses
import inspect
import json
import subprocess
import sys
from collections.abc import Mapping

import pytest

from doodle4d.core.config.stages import Stage, stage_label
from doodle4d.core.errors import Doodle4DError
from doodle4d.core.worker import protocol
from doodle4d.core.worker.protocol import decode, encode

DOCUMENT = {"format": "4doodle", "control_points": [[[0.0, 0.0, 0.0]] * 4]}
EXAMPLES = {
    "probe": protocol.Probe(),
    "generate": protocol.Generate(
        request={"prompt": "a horse"},
        checkpoint="/tmp/run.pt",
        init_points=[[[0.0, 0.0, 0.0]] * 4],
        locked=[0],
        mesh={"name": "Cube", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "faces": [[0, 1, 2]]},
        keep_alive=True,
    ),
    "animate": protocol.Animate(document=DOCUMENT, request={"motion_prompt": "jumping"}, outputs="/tmp/out"),
    "pipeline": protocol.Pipeline(generate={"prompt": "a cat"}, animate=None, outputs="/tmp/out"),
    "export": protocol.Export(document=DOCUMENT, path="/tmp/a.glb"),
    "download": protocol.Download(models=["owner/name", "/models/local"]),
    "cancel": protocol.Cancel(),
    "ready": protocol.Ready(torch="2.5.0"),
    "progress": protocol.Progress(Stage.STAGE1, 5, 4000, 0.25, {"sds": 0.2}, [[[0.0, 1.0, 2.0]] * 4]),
    "download progress": protocol.Progress(
        Stage.DOWNLOAD, 1, 2, 0.0, model="a/b", bytes=10, bytes_total=20, files=1, files_total=3
    ),
    "line-init preview": protocol.Progress(Stage.STAGE1, 0, 150, 0.0, control_points=[], lines_cached=True),
    "result": protocol.Result(document=DOCUMENT, cancelled=False),
    "error": protocol.Error(message="The model 'x' does not exist; set it in the panel."),
    "probe info": protocol.ProbeInfo("3.11.7", "2.5.0", False, ["cpu"], "/cache", None),
    "exported": protocol.Exported(path="/tmp/a.glb"),
    "downloaded": protocol.Downloaded(models=[{"model": "a/b", "status": "cached", "path": "/c"}]),
    "exit": protocol.Exit(code=1),
}
RELAY_EXAMPLES = {
    "ray_batch": protocol.RayBatch(cluster={"address": "local"}, jobs=[{"key": "cube"}]),
    "ready": protocol.RayReady(workers=2, num_cpus=1),
    "started": protocol.Started(worker="10.0.0.1:42", key="cube", attempts=1),
    "progress": protocol.RayProgress(Stage.STAGE2, 100, 1000, 0.5, key="cube", attempts=1),
    "retry": protocol.Retry(key="cube", attempts=1, reason="RayActorError: gone"),
    "result": protocol.RayResult(DOCUMENT, {"sketch.svg": "PHN2Zz4="}, None, 0, 1.5, "w", "cube", 1),
    "error": protocol.RayError(message="its model does not load", key="cube", attempts=2),
    "end": protocol.End(),
    "fatal": protocol.Fatal(message="The backend Python has no ray."),
}


def family_of(message: protocol.Message) -> protocol.Family:
    for family in (protocol.REQUESTS, protocol.EVENTS, protocol.RELAY_REQUESTS, protocol.RELAY_EVENTS):
        if family.kinds.get(message.kind) is type(message):
            return family
    raise AssertionError(f"{type(message).__name__} is in no family")


@pytest.mark.parametrize("message", [*EXAMPLES.values(), *RELAY_EXAMPLES.values()], ids=repr)
def test_every_kind_reads_back_as_it_was_written(message):
    line = encode(message)
    assert line.endswith("\n") and "\n" not in line[:-1]
    back = decode(line, family_of(message))
    assert type(back) is type(message) and back == message
    assert json.loads(line) == message.wire() and json.loads(line)["type"] == message.kind


def test_every_kind_of_every_family_has_an_example_and_a_docstring_per_field():
    kinds = {cls for family in (protocol.REQUESTS, protocol.EVENTS) for cls in family.kinds.values()}
    relay = {cls for f in (protocol.RELAY_REQUESTS, protocol.RELAY_EVENTS) for cls in f.kinds.values()}
    assert kinds == {type(m) for m in EXAMPLES.values()}
    assert relay == {type(m) for m in RELAY_EXAMPLES.values()}
    for cls in kinds | relay:
        assert cls.__doc__, cls
        lines = inspect.getsource(cls).splitlines()
        for f in dataclasses.fields(cls):
            at = next(i for i, line in enumerate(lines) if line.startswith(f"    {f.name}:"))
            assert lines[at + 1].strip().startswith('"""'), f"{cls.__name__}.{f.name} has no docstring"


def test_the_wire_is_the_bare_dicts_it_replaced():
    """Same keys, same values: an optional request field is left out while None, a progress event
    always carries its terms and control points, a download's only the fields it has."""
    generate = protocol.Generate(request={"prompt": "a horse"})
    assert json.loads(encode(generate)) == {"type": "generate", "request": {"prompt": "a horse"}}
    assert json.loads(encode(protocol.Progress("stage1", 1, 3, 0.5))) == {
        "type": "progress", "stage": "stage1", "iteration": 1, "total": 3, "loss": 0.5, "terms": {},
        "control_points": None,
    }  # fmt: skip
    pipeline = json.loads(encode(protocol.Pipeline(generate={}, outputs="/o")))
    assert pipeline == {"type": "pipeline", "generate": {}, "animate": None, "outputs": "/o"}
    assert "NaN" in encode(protocol.Progress("stage1", 1, 3, float("nan")))  # a diverged loss still goes


def test_a_message_is_read_by_its_attributes_and_its_dict_is_only_the_wires():
    event = EXAMPLES["download progress"]
    assert event.kind == "progress" and event.stage == "download" and event.status is None
    wire = event.wire()
    assert "bytes" in wire and "what" not in wire and wire["files_total"] == 3
    assert not isinstance(event, Mapping)
    with pytest.raises(TypeError):
        event["stage"]  # no longer a dict
    assert event == protocol.from_wire(wire) and event != wire


@pytest.mark.parametrize(
    ("line", "needle"),
    [
        ('{"type": "teleport"}', "does not know the request 'teleport'"),
        ('{"type": 5}', "does not know the request 5"),
        ('{"type": "generate"}', "The 'generate' request has no 'request'"),
        ('{"type": "generate", "request": "a horse"}', "'request' must be an object, not 'a horse'"),
        ('{"type": "generate", "request": {}, "locked": 3}', "'locked' must be a list or null, not 3"),
        ('{"type": "download", "models": "a/b"}', "'models' must be a list"),
        ('{"type": "export", "document": {}, "path": true}', "'path' must be text, not True"),
        ("[1, 2]", "no request object"),
        ("not json", "not valid JSON"),
        ("9" * 5000, "too long to read"),
        ('{"type": "generate", "request": {"seed": NaN}}', "not a number"),
    ],
)
def test_a_bad_request_line_is_refused_in_one_sentence(line, needle):
    with pytest.raises(Doodle4DError) as caught:
        decode(line, protocol.REQUESTS)
    text = str(caught.value)
    assert needle in text and "\n" not in text and text.count(". ") == 0 and text.endswith("."), text


@pytest.mark.parametrize(
    ("line", "needle"),
    [
        ('{"type": "progress", "stage": "stage1", "iteration": "1", "total": 3, "loss": 0.1}', "'iteration'"),
        ('{"type": "progress", "stage": "stage1", "iteration": true, "total": 3, "loss": 0.1}', "an integer"),
        ('{"type": "result", "document": {}}', "no 'cancelled'"),
        ('{"type": "result", "document": {}, "cancelled": 0}', "true or false"),
        ('{"type": "ray_batch", "cluster": {}, "jobs": []}', "does not know the event 'ray_batch'"),
    ],
)
def test_a_bad_event_line_is_refused_in_one_sentence(line, needle):
    with pytest.raises(Doodle4DError) as caught:
        decode(line)
    assert needle in str(caught.value) and "\n" not in str(caught.value), caught.value


def test_each_conversation_reads_its_own_kinds():
    """``ready``, ``progress``, ``result`` and ``error`` are spelt alike in both conversations."""
    line = encode(protocol.RayReady(workers=1, num_cpus=1))
    assert isinstance(decode(line, protocol.RELAY_EVENTS), protocol.RayReady)
    with pytest.raises(Doodle4DError, match="'torch'"):
        decode(line)


def test_the_stages_keep_their_wire_spelling_and_labels():
    assert [s.value for s in Stage] == ["stage1", "stage2", "download"]
    assert Stage.STAGE1 == "stage1" and json.dumps({Stage.STAGE2: Stage.STAGE2}) == '{"stage2": "stage2"}'
    assert [s.label for s in Stage] == ["Stage I", "Stage II", "Downloading"]
    assert Stage.numbered(2) is Stage.STAGE2 and stage_label("stage1") == "Stage I"
    assert stage_label("stage3") == "stage3"  # a newer worker's stage is shown as it is spelt
    event = decode(encode(protocol.Progress("stage2", 1, 2, 0.0)))
    assert event.stage is Stage.STAGE2


def test_the_stage_labels_are_what_the_panel_and_the_batch_show():
    from doodle4d.batch.progress import padded_label
    from doodle4d.core.config.estimate import Estimate

    assert [padded_label(s) for s in ("stage1", "stage2")] == ["Stage I ", "Stage II"]
    estimate = Estimate(2, "cpu", "float32", 10, None, None, None, "no measurement")
    assert estimate.summary() == "Stage II: no estimate for cpu float32 (no measurement)"


def test_the_protocol_imports_without_torch_or_numpy():
    code = (
        "import sys, doodle4d.core.worker.protocol\n"
        "bad = {'torch', 'numpy', 'bpy'} & set(sys.modules)\n"
        "sys.exit(f'imported {sorted(bad)}' if bad else 0)"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd="/", capture_output=True, text=True)
    assert result.returncode == 0, result.stderr or result.stdout
