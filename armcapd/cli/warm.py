"""``armcapd warm``: compile the numba kernels into numba's on-disk cache, as ``armcapd run``
does before it opens the device; ``make setup`` runs it, so the first ``run`` on a fresh machine
loads them in seconds instead of compiling them for a minute or more."""

import time


def register(sub):
    p = sub.add_parser("warm", help="compile the kernels into numba's on-disk cache, so the next "
                                    "`armcapd run` starts at once (`make setup` runs it)")
    p.add_argument("-c", "--config", metavar="CFG", help="the config whose converter's sample "
                   "width to compile for (default: the shipped synthetic rig's)")
    p.set_defaults(func=run)


def run(args):
    from armcapd import config, live_kernel
    from armcapd.daemon import motion_worker
    from armcapd.estimate import guided
    cfg = config.load(args.config) if args.config else None
    t0 = time.monotonic()
    live_kernel.warm(None if cfg is None or cfg.physical else cfg)
    guided.warm()
    motion_worker.warm()
    print(f"kernels warm in {time.monotonic() - t0:.1f} s (numba's cache: next to each module, "
          f"or NUMBA_CACHE_DIR)")
