"""Functions compiled for one scene, cached by the module that compiles them and let go with the scene.

`env.get_core` keeps only the few most recently used compiled scenes (`Core`s): one holds ~6,000 memory
maps of XLA's CPU code and Linux allows 65,530 per process. A module that jits its own per-scene function
(the expert's policy, evaluation's scanned action block) must not keep an evicted scene alive, so
`@per_scene.cache` keys its entries by the Core in a `weakref.WeakKeyDictionary` and hands the builder a
`weakref.proxy` of the Core, not the Core: a cached function that closed over the Core itself would hold
its own key, and the entry would never go. Once get_core has evicted a Core and its last user drops it,
its entries (and the executables compiled for them) are released with it.
"""

from __future__ import annotations

import functools
import inspect
import weakref


def cache(build):
    """Decorator: `build(core, *args)` -> a function for that scene, built once per (core, args).

    Arguments are matched to `build`'s signature with its defaults, so `f(core)` and `f(core, default)`
    share one entry (one compile). `build` gets a weak proxy of the core: use it while tracing, never
    store it elsewhere. `f.entries` is the cache itself ({core: {args: function}}).
    """
    signature = inspect.signature(build)
    by_core = weakref.WeakKeyDictionary()

    @functools.wraps(build)
    def cached(core, *args, **kwargs):
        bound = signature.bind(core, *args, **kwargs)
        bound.apply_defaults()
        key = tuple(bound.arguments.values())[1:]
        entries = by_core.setdefault(core, {})
        if key not in entries:
            entries[key] = build(weakref.proxy(core), *key)
        return entries[key]
    cached.entries = by_core
    return cached
