"""Symbolic models and the code generator: CasADi expressions → C in `generated/`.

Stages (see `emitter.generate`): build the CasADi functions, emit them with CasADi's
`CodeGenerator`, render the jinja2 glue, write `manifest.json`, compile on demand
(`build.py`, stdlib only, so the runtime can rebuild without CasADi).
"""
