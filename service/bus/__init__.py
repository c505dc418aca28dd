"""The Zenoh bus of one table: keys, config, the session node, the sink stage and schemas."""

from gazetable.service.bus.config import (BusConfig, BusConfigError, TableKeys, bus_config_from,
                                          client_config)
from gazetable.service.bus.node import BusClosedError, TableBus
from gazetable.service.bus.sender import BusSender
from gazetable.service.bus.stage import BusStage

__all__ = ["BusConfig", "BusConfigError", "BusClosedError", "BusSender", "BusStage", "TableBus", "TableKeys",
           "bus_config_from", "client_config"]
