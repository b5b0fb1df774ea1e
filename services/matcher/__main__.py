"""Entry point: `python -m services.matcher --help`."""

from aba_runtime.process import service_main

from .service import MatcherService, add_args, build

main = service_main(MatcherService, "ABA functional-correspondence matcher worker (one of the pool).",
                    add_args=add_args, build=build)

if __name__ == "__main__":
    raise SystemExit(main())
