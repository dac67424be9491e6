"""Command line: ``attnops list`` (operators, implementations, what runs here) and
``attnops bench`` (every implementation timed side by side at a named shape: :mod:`attnops.bench`)."""

from __future__ import annotations

import argparse
import sys

import torch

from .registry import Implementation, Registry, registry


def _devices_here() -> list[str]:
    return ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _where_it_runs(impl: Implementation) -> str:
    missing = impl.unavailable_reason()
    if missing:
        return f"not here: {missing}"
    here = [d for d in impl.devices if d in _devices_here()]
    if not here:
        return f"not here: needs {' or '.join(impl.devices)} (this machine has {', '.join(_devices_here())})"
    parts = []
    for device in here:
        auto = f"auto priority {impl.priority[device]}" if device in impl.priority else "explicit impl= only"
        parts.append(f"{device} ({auto})")
    return "runs here on " + ", ".join(parts)


def format_listing(reg: Registry = registry) -> str:
    """The text ``attnops list`` prints."""
    lines = []
    for name in reg.list_operators():
        op = reg.get(name)
        source = "" if op.source == "builtin" else f"  [{op.source}]"
        lines.append(f"{name}{source}: {op.description}")
        for impl_name in reg.list_implementations(name):
            impl = op.implementations[impl_name]
            dtypes = ",".join(str(d).replace("torch.", "") for d in impl.dtypes)
            grad = "fwd+bwd" if impl.differentiable else "fwd only"
            lines.append(f"  {impl_name:<10} {_where_it_runs(impl)}; dtypes {dtypes}; {grad}")
            if impl.description:
                lines.append(f"  {'':<10} {impl.description}")
    for plugin, error in reg.plugin_errors:
        lines.append(f"plugin {plugin!r} FAILED to load: {error}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="attnops", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="every operator and implementation, and whether it runs here")
    from . import bench

    bench.add_arguments(
        sub.add_parser(
            "bench",
            help="FLOPs, median time, GFLOP/s and speed-up over the reference of every implementation",
            description=bench.__doc__.split("\n\n")[0],
        )
    )
    args = parser.parse_args(argv)
    if args.command == "bench":
        return bench.main(args)
    if args.command == "list":
        print(f"attnops on torch {torch.__version__}, devices here: {', '.join(_devices_here())}")
        print(format_listing())
        return 0
    parser.error(f"unknown command {args.command!r}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
