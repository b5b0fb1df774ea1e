"""Entry point: `python -m services.detector --help`."""

from aba_runtime.process import service_main

from .service import DetectorService, add_args, build

main = service_main(DetectorService, "ABA OOD detector over the ID embedding bank.", add_args=add_args, build=build)

if __name__ == "__main__":
    raise SystemExit(main())
