"""A TCP relay between one boat's SuperNode and the SuperLink that counts
the bytes of the link, both ways, as they pass (measured, not computed),
and can make the link worse: delay every chunk, drop a connection at
random, or cut the link altogether.

    python relay.py --boat b1 --listen 127.0.0.1:9401 --target 127.0.0.1:9300 \
        --stats DIR/b1.json [--delay-ms 50] [--drop 0.01]

Counts go to `--stats` as JSON (`boat`, `up`: SuperNode to SuperLink,
`down`, `connections`, `cut`), rewritten within 0.1 s of a change and on
exit. SIGUSR1 cuts the link (every open connection is closed and new ones
are refused) until SIGUSR2 restores it; SIGTERM stops the relay."""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import signal


class Link:
    def __init__(self, args):
        self.args = args
        self.up = 0
        self.down = 0
        self.connections = 0
        self.cut = False
        self.open: set[asyncio.StreamWriter] = set()
        self.dirty = asyncio.Event()

    def write_stats(self) -> None:
        tmp = self.args.stats + ".tmp"
        with open(tmp, "w") as f:
            json.dump({"boat": self.args.boat, "up": self.up, "down": self.down,
                       "connections": self.connections, "cut": self.cut}, f)
        os.replace(tmp, self.args.stats)

    async def flusher(self) -> None:
        while True:
            await self.dirty.wait()
            self.dirty.clear()
            self.write_stats()
            await asyncio.sleep(0.1)

    def set_cut(self, cut: bool) -> None:
        self.cut = cut
        if cut:
            for w in list(self.open):
                w.transport.abort()
        self.dirty.set()

    async def pipe(self, reader, writer, direction: str, peer) -> None:
        try:
            while not self.cut:
                chunk = await reader.read(65536)
                if not chunk:
                    break
                if self.args.delay_ms:
                    await asyncio.sleep(self.args.delay_ms / 1000)
                if self.args.drop and random.random() < self.args.drop:
                    break
                if self.cut:
                    break
                writer.write(chunk)
                await writer.drain()
                if direction == "up":
                    self.up += len(chunk)
                else:
                    self.down += len(chunk)
                self.dirty.set()
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            for w in (writer, peer):
                w.transport.abort()

    async def handle(self, client_r, client_w) -> None:
        if self.cut:
            client_w.transport.abort()
            return
        host, port = self.args.target.rsplit(":", 1)
        try:
            server_r, server_w = await asyncio.open_connection(host, int(port))
        except OSError:
            client_w.transport.abort()
            return
        self.connections += 1
        self.open.update({client_w, server_w})
        await asyncio.gather(
            self.pipe(client_r, server_w, "up", client_w),
            self.pipe(server_r, client_w, "down", server_w),
        )
        self.open.difference_update({client_w, server_w})


async def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--boat", required=True)
    p.add_argument("--listen", required=True)
    p.add_argument("--target", required=True)
    p.add_argument("--stats", required=True)
    p.add_argument("--delay-ms", type=float, default=0.0)
    p.add_argument("--drop", type=float, default=0.0)
    args = p.parse_args()
    link = Link(args)
    link.write_stats()
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    loop.add_signal_handler(signal.SIGUSR1, link.set_cut, True)
    loop.add_signal_handler(signal.SIGUSR2, link.set_cut, False)
    loop.add_signal_handler(signal.SIGTERM, stop.set)
    loop.add_signal_handler(signal.SIGINT, stop.set)
    host, port = args.listen.rsplit(":", 1)
    server = await asyncio.start_server(link.handle, host, int(port))
    flusher = asyncio.create_task(link.flusher())
    async with server:
        await stop.wait()
    flusher.cancel()
    link.write_stats()


if __name__ == "__main__":
    asyncio.run(main())
