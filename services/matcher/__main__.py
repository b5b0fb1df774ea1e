"""Entry point: `python -m services.matcher --help`."""

from aba.service import service_main

from .service import MatcherService

main = service_main(MatcherService, "ABA functional-correspondence matcher worker.")

if __name__ == "__main__":
    raise SystemExit(main())
