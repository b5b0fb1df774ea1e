"""Entry point: `python -m services.policy --help`."""

from aba_runtime.process import service_main

from .service import PolicyService, add_args, build

main = service_main(PolicyService, "ABA visuomotor diffusion policy server.", add_args=add_args, build=build)

if __name__ == "__main__":
    raise SystemExit(main())
