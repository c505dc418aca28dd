"""The robot-side reference client (issue 8).

It uses only the published Zenoh interface: key expressions and JSON payloads described by the
JSON Schemas shipped with gazetable. It imports no other gazetable module (an import-linter
contract checks this), so it shows exactly what a robot integrator can rely on.
"""
