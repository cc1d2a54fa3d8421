"""The buffers' reference text: every public method documented, signatures with real types, and the stub
(python/pe_ddpg/_core.pyi) in agreement with what the bindings declare."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path
from typing import Any

import pe_ddpg
import pytest
from pe_ddpg import _core

PUBLIC = [pe_ddpg.PrioritizedReplayBuffer, pe_ddpg.RankPrioritizedReplayBuffer, pe_ddpg.ReplayBuffer, pe_ddpg.Batch]
ENGINE = [_core.PrioritizedReplayBuffer, _core.RankPrioritizedReplayBuffer, _core.ReplayBuffer, _core.Batch]
# The source tree's stub where the tests run from a checkout (the one being edited), else the installed one.
_SOURCE_STUB = Path(__file__).resolve().parents[1] / "python" / "pe_ddpg" / "_core.pyi"
STUB = _SOURCE_STUB if _SOURCE_STUB.exists() else Path(_core.__file__).with_name("_core.pyi")
# What the number arguments must be called in a signature.
NUMBER_TYPES = {"batch_size": "int", "capacity": "int", "beta": "float", "alpha": "float", "eps": "float",
                "min_priority": "float", "seconds": "float", "spin": "float", "seed": "int | None"}


def split_top_level(text: str, separator: str = ",") -> list[str]:
    parts, depth, start = [], 0, 0
    for i, char in enumerate(text):
        depth += (char in "[(") - (char in "])")
        if char == separator and depth == 0:
            parts.append(text[start:i].strip())
            start = i + 1
    return [*parts, text[start:].strip()] if text.strip() else parts


def engine_signature(function: Any) -> tuple[str, list[tuple[str, str, str | None, bool]]]:
    """The binding's signature line and its parameters (name, annotation, default, keyword-only), without self."""
    line = function.__doc__.split("\n", 1)[0]
    inside = line[line.index("(") + 1:line.rindex(")")]
    parameters, keyword_only = [], False
    for part in split_top_level(inside):
        if part == "*":
            keyword_only = True
            continue
        name, _, rest = part.partition(": ")
        annotation, _, default = rest.partition(" = ")
        if name != "self":
            parameters.append((name, annotation, default or None, keyword_only))
    return line, parameters


def engine_text(member: Any) -> str:
    """A member's docstring without the signature line pybind11 puts first."""
    doc = inspect.getdoc(member) or ""
    first, _, rest = doc.partition("\n")
    return rest.strip() if first.startswith(getattr(member, "__name__", "\0") + "(") else doc.strip()


def public_members(cls: type) -> dict[str, Any]:
    names = {name for klass in cls.__mro__ if klass is not object for name in vars(klass)
             if not name.startswith("_") or name in ("__init__", "__len__")}
    return {name: inspect.getattr_static(cls, name) for name in sorted(names)}


@pytest.mark.parametrize("cls", PUBLIC, ids=lambda cls: cls.__name__)
def test_every_public_member_has_a_docstring_beyond_its_signature(cls: type) -> None:
    members = public_members(cls)
    assert {"sample", "add", "update_priorities"} <= set(members) or cls is pe_ddpg.Batch
    for name, member in members.items():
        if cls is pe_ddpg.Batch and name == "__init__":
            continue  # a Batch comes only from sample(): it has no constructor
        target = member.__func__ if isinstance(member, classmethod | staticmethod) else member
        text = engine_text(target)
        assert len(text.split()) >= 3, f"{cls.__name__}.{name} has no docstring beyond its signature: {text!r}"


@pytest.mark.parametrize("cls", ENGINE[:3], ids=lambda cls: cls.__name__)
def test_methods_that_take_arguments_document_them_and_what_they_raise(cls: type) -> None:
    for name, member in public_members(cls).items():
        if not callable(member) or name == "__len__":
            continue
        _, parameters = engine_signature(member)
        text = engine_text(member)
        assert "Raises:" in text, f"{cls.__name__}.{name}"
        for parameter, *_ in parameters:
            assert f"    {parameter}: " in text, f"{cls.__name__}.{name} does not document {parameter}"


def engine_functions() -> list[tuple[str, Any]]:
    found = [("precise_wait", _core.precise_wait)]
    for cls in ENGINE:
        found += [(f"{cls.__name__}.{name}", member) for name, member in vars(cls).items()
                  if callable(member) and (member.__doc__ or "").startswith(f"{name}(")]
    return found


@pytest.mark.parametrize(("name", "function"), engine_functions(), ids=[name for name, _ in engine_functions()])
def test_no_signature_says_object(name: str, function: Any) -> None:
    line, parameters = engine_signature(function)
    assert "object" not in line, line
    for parameter, annotation, _, _ in parameters:
        if parameter in NUMBER_TYPES:
            assert annotation == NUMBER_TYPES[parameter], f"{name}: {parameter}: {annotation}"


def stub_classes() -> dict[str, dict[str, ast.FunctionDef]]:
    """Each class of the stub with its methods, the base class's included; the module's functions as ''."""
    tree = ast.parse(STUB.read_text())
    classes: dict[str, dict[str, ast.FunctionDef]] = {"": {}}
    for node in tree.body:
        if isinstance(node, ast.FunctionDef):
            classes[""][node.name] = node
        elif isinstance(node, ast.ClassDef):
            methods: dict[str, ast.FunctionDef] = {}
            for base in node.bases:
                methods.update(classes[ast.unparse(base)])
            methods.update({item.name: item for item in node.body if isinstance(item, ast.FunctionDef)})
            classes[node.name] = methods
    return classes


def stub_parameters(function: ast.FunctionDef) -> list[tuple[str, str, str | None, bool]]:
    arguments = function.args
    positional = arguments.args[1:] if arguments.args and arguments.args[0].arg == "self" else arguments.args
    defaults: list[ast.expr | None] = [None] * (len(positional) - len(arguments.defaults)) + list(arguments.defaults)
    out = [(a.arg, ast.unparse(a.annotation) if a.annotation else "", d and repr(ast.literal_eval(d)), False)
           for a, d in zip(positional, defaults, strict=True)]
    out += [(a.arg, ast.unparse(a.annotation) if a.annotation else "", d and repr(ast.literal_eval(d)), True)
            for a, d in zip(arguments.kwonlyargs, arguments.kw_defaults, strict=True)]
    return out


def summary(text: str) -> str:
    return " ".join(text.split("\n\n", 1)[0].split())


@pytest.mark.parametrize("cls", [*ENGINE, None], ids=lambda cls: cls.__name__ if cls else "module")
def test_the_stub_declares_what_the_bindings_do(cls: type | None) -> None:
    stub = stub_classes()[cls.__name__ if cls else ""]
    runtime = ({name: member for name, member in vars(cls).items() if name not in ("__module__", "__doc__")
                and not name.startswith("_pybind11") and not (cls is _core.Batch and name in ("__init__", "__repr__"))}
               if cls else {name: member for name, member in vars(_core).items()
                          if not name.startswith("_") and callable(member) and not isinstance(member, type)})
    inherited = {name for name in stub if cls and name not in vars(cls)}
    assert set(runtime) == set(stub) - inherited, "the stub and the bindings declare other members"
    for name, member in runtime.items():
        node = stub[name]
        is_property = any(ast.unparse(d) == "property" for d in node.decorator_list)
        assert is_property == isinstance(member, property), name
        if not is_property:
            _, parameters = engine_signature(member)
            declared = stub_parameters(node)
            assert [p[0] for p in declared] == [p[0] for p in parameters], name
            assert [p[3] for p in declared] == [p[3] for p in parameters], f"{name}: keyword-only"
            for (parameter, _, ours, _), (_, annotation, theirs, _) in zip(declared, parameters, strict=True):
                assert ours == (theirs and repr(ast.literal_eval(theirs))), f"{name}({parameter}): default"
                if parameter in NUMBER_TYPES:
                    assert annotation == NUMBER_TYPES[parameter]
        docstring = ast.get_docstring(node)
        if not name.startswith("_") or name in ("__init__", "__len__"):
            assert docstring is not None, f"the stub's {name} has no docstring"
            assert summary(docstring) == summary(engine_text(member)), name


def test_class_docstrings_agree() -> None:
    tree = ast.parse(STUB.read_text())
    docs = {node.name: ast.get_docstring(node) for node in tree.body if isinstance(node, ast.ClassDef)}
    for cls in ENGINE:
        assert summary(docs[cls.__name__] or "") == summary(cls.__doc__ or ""), cls.__name__
