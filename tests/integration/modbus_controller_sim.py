#!/usr/bin/python3
"""A Modbus TCP motion controller for the integration tests (pymodbus 3.0 server).

Simulates the controller documented in docs/hardware.md ("Modbus register map"), unit id 1,
holding registers, 32-bit values high word first:
   0-1  target position    int32   counts (1 count = 1 um)
   2-3  velocity           uint32  counts/s
   4-5  acceleration       uint32  counts/s^2
   6    command            uint16  1 = start, 2 = stop, 3 = clear fault
   7    status             uint16  bit 0 moving, bit 1 fault
   8-9  actual position    int32   counts
  10    fault code         uint16
  90    test control       uint16  1 = drop every client connection, 2 = raise fault 7,
                                   3 = stop answering for 1 s (a stalled controller)
Registers exist up to address 99; reading beyond gives exception 2 (illegal data address).
Requests to any unit id but 1 are not answered (the client times out).

Motion is a trapezoid: accelerate, cruise at the commanded velocity, decelerate onto the target,
integrated on a 1 ms tick. Prints "READY <port>" on stdout once it listens.
"""
import argparse
import asyncio
import math
import sys
import time
import types

try:  # pymodbus.server imports pyserial at load time even for TCP; it is not needed here
    import serial  # noqa: F401
    import serial_asyncio  # noqa: F401
except ImportError:
    sys.modules.setdefault("serial", types.ModuleType("serial"))
    _serial_asyncio = types.ModuleType("serial_asyncio")
    _serial_asyncio.create_serial_connection = None
    sys.modules["serial_asyncio"] = _serial_asyncio

from pymodbus.datastore import ModbusSequentialDataBlock, ModbusServerContext, ModbusSlaveContext
from pymodbus.server.async_io import ModbusTcpServer

N_REGISTERS = 100
TARGET, VELOCITY, ACCEL, COMMAND, STATUS, ACTUAL, FAULT, TEST = 0, 2, 4, 6, 7, 8, 10, 90


def s32(hi, lo):
    v = (hi << 16) | lo
    return v - (1 << 32) if v & 0x80000000 else v


def words(v):
    v &= 0xFFFFFFFF
    return [v >> 16, v & 0xFFFF]


class Controller:
    def __init__(self, start_counts):
        self.pos = float(start_counts)
        self.vel = 0.0
        self.moving = False
        self.fault = 0
        self.target = start_counts
        self.vmax = 1000.0
        self.accel = 1000.0
        self.drop_requested = False

    def command(self, block, cmd):
        if cmd == 1 and not self.fault:
            regs = block.getValues(1, 6)  # pymodbus blocks are 1-based
            self.target = s32(regs[TARGET], regs[TARGET + 1])
            self.vmax = max(1.0, float((regs[VELOCITY] << 16) | regs[VELOCITY + 1]))
            self.accel = max(1.0, float((regs[ACCEL] << 16) | regs[ACCEL + 1]))
            self.moving = True
        elif cmd == 2:
            self.moving = False
            self.vel = 0.0
        elif cmd == 3:
            self.fault = 0

    def tick(self, dt):
        if not self.moving:
            return
        d = self.target - self.pos
        if abs(d) < 0.5 and abs(self.vel) * dt < 1.0:
            self.pos = float(self.target)
            self.vel = 0.0
            self.moving = False
            return
        direction = 1.0 if d > 0 else -1.0
        v_stop = math.sqrt(2.0 * self.accel * abs(d))  # fastest speed that can still stop on target
        speed = min(abs(self.vel) + self.accel * dt, self.vmax, v_stop)
        step = speed * dt
        if step >= abs(d):
            self.pos = float(self.target)
            self.vel = 0.0
            self.moving = False
        else:
            self.pos += direction * step
            self.vel = direction * speed


class ControllerBlock(ModbusSequentialDataBlock):
    """Holding registers that act on writes to the command and test-control registers."""

    def __init__(self, ctl):
        super().__init__(1, [0] * N_REGISTERS)
        self.ctl = ctl

    def setValues(self, address, values):  # noqa: N802 (pymodbus API)
        super().setValues(address, values)
        for i, v in enumerate(values if isinstance(values, list) else [values]):
            reg = address - 1 + i
            if reg == COMMAND:
                self.ctl.command(self, v)
            elif reg == TEST and v == 1:
                self.ctl.drop_requested = True
            elif reg == TEST and v == 2:
                self.ctl.fault = 7
                self.ctl.moving = False
            elif reg == TEST and v == 3:
                time.sleep(1.0)  # blocks the event loop: no request is answered meanwhile

    def publish(self):
        status = (1 if self.ctl.moving else 0) | (2 if self.ctl.fault else 0)
        super().setValues(1 + STATUS, [status])
        super().setValues(1 + ACTUAL, words(int(round(self.ctl.pos))))
        super().setValues(1 + FAULT, [self.ctl.fault])


async def run(port):
    ctl = Controller(0)
    block = ControllerBlock(ctl)
    block.publish()
    slave = ModbusSlaveContext(hr=block, zero_mode=False)
    context = ModbusServerContext(slaves={1: slave}, single=False)
    server = ModbusTcpServer(context, address=("127.0.0.1", port), allow_reuse_address=True,
                             ignore_missing_slaves=True)
    serve = asyncio.ensure_future(server.serve_forever())
    await server.serving
    print(f"READY {port}", flush=True)
    last = time.monotonic()
    while not serve.done():
        await asyncio.sleep(0.001)
        now = time.monotonic()
        ctl.tick(now - last)
        last = now
        block.publish()
        if ctl.drop_requested:
            ctl.drop_requested = False
            for handler in list(server.active_connections.values()):
                handler.transport.close()


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, required=True)
    args = parser.parse_args()
    try:
        asyncio.run(run(args.port))
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
