"""Settings and their documentation as the launcher uses them: a class's field docstrings (the launcher's help) and
a settings object as the environment variables its service reads."""

from __future__ import annotations

import ast
import inspect
import itertools
import json
import textwrap

from pydantic_settings import BaseSettings

__all__ = ["field_docs", "settings_environment"]


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a class, one line each (the launcher's help is these)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body if isinstance(tree.body[0], ast.ClassDef) else []
    docs = {}
    for node, following in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(following, ast.Expr)
            and isinstance(following.value, ast.Constant)
            and isinstance(following.value.value, str)
        ):
            docs[node.target.id] = " ".join(following.value.value.split())
    return docs


def settings_environment(settings: BaseSettings) -> dict[str, str]:
    """Settings as the environment variables its class reads (None values left out: they are the default)."""
    prefix = type(settings).model_config.get("env_prefix", "")
    env = {}
    for name, value in settings.model_dump(mode="json").items():
        if value is not None:
            text = value if isinstance(value, str) else json.dumps(value)
            env[f"{prefix}{name.upper()}"] = text
    return env
