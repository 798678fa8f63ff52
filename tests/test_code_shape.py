"""The shape the code keeps (issue 40): small role processes, no type checks the Bus already makes."""

import ast
from pathlib import Path

from fewhug.bus import codec

ROOT = Path(__file__).resolve().parents[1]
#: each role's process: its Node subclass and the functions around it, and the launcher that supervises them
NODE_FILES = [ROOT / name for name in (
    "fewhug/node.py", "learner/service.py", "selector/service.py", "actors/service.py", "labeller_gateway/service.py",
    "labeller_gateway/app.py", "labeller_gateway/bus_labeller.py", "fewhug/recorder.py", "fewhug/launcher.py")]
MAX_LINES = 60


def long_functions(paths) -> list[str]:
    out = []
    for path in paths:
        for fn in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)) and fn.end_lineno - fn.lineno + 1 > MAX_LINES:
                out.append(f"{path.name}:{fn.lineno} {fn.name} ({fn.end_lineno - fn.lineno + 1} lines)")
    return out


def message_type_checks(paths) -> list[str]:
    message_classes = {cls.__name__ for cls in codec.MESSAGES.values()}
    out = []
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "isinstance" and len(node.args) == 2:
                kinds = node.args[1].elts if isinstance(node.args[1], ast.Tuple) else [node.args[1]]
                if any(getattr(k, "id", getattr(k, "attr", None)) in message_classes for k in kinds):
                    out.append(f"{path.name}:{node.lineno}")
    return out


def test_no_function_of_a_role_process_is_over_60_lines():
    long = long_functions(NODE_FILES)
    assert not long, "split these into methods with names: " + "; ".join(long)


def test_no_node_checks_a_message_type_the_bus_already_checked():
    """The Bus drops (and counts) a message of the wrong type for its channel (fewhug.bus.channels), so a
    callback that checks it again is dead code that hides where types are guaranteed."""
    found = message_type_checks(NODE_FILES)
    assert not found, "isinstance checks of bus messages left in: " + ", ".join(found)


def test_the_checks_find_what_they_are_meant_to_catch(tmp_path):
    # the two checks above would pass vacuously if they looked at nothing
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_LINES))
    sample = tmp_path / "sample.py"
    sample.write_text(f"def on_msg(key, msg):\n    if isinstance(msg, codec.TrajectoryMsg):\n        pass\n{body}\n"
                      "def short(reply):\n    return isinstance(reply, (int, LabelAnswer))\n")
    assert long_functions([sample]) == [f"sample.py:1 on_msg ({MAX_LINES + 3} lines)"]
    assert message_type_checks([sample]) == ["sample.py:2", f"sample.py:{MAX_LINES + 5}"]
