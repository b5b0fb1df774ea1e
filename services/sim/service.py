"""The sim service's Zenoh adapter (Franka Panda MuJoCo simulator).

It announces liveliness and answers status queries; its keys are listed in proto/KEYS.md.
"""

from aba.service import Service


class SimService(Service):
    name = "sim"
