"""The expert service's Zenoh adapter (expert gateway (answers the robot's correspondence questions)).

It announces liveliness and answers status queries; its keys are listed in proto/KEYS.md.
"""

from aba.service import Service


class ExpertService(Service):
    name = "expert"
