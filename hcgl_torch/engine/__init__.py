"""The Runner's masked path: the control cycle as one sync-free function, compiled with
``Runner(env, graph, compile="aot" | "dynamo")`` (``docs/engine.md``). Its host loop is
:class:`~hcgl_torch.engine.masked_path.MaskedEngine`, a base class of the Runner."""
