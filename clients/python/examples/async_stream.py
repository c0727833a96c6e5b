"""asyncio: stream frames from an async generator (here: a video read in a thread)."""

import asyncio
import sys

from strm_client import video_frames
from strm_client.aio import AsyncClient


async def frames(path):
    for f in video_frames(path, every_s=1.0):
        yield f
        await asyncio.sleep(0)


async def main(path, server):
    async with AsyncClient(server) as client:
        await client.wait_ready(timeout_s=30)  # the same methods as Client, awaited
        async for r in client.stream(frames(path)):
            print(r.sequence, r.fix)


asyncio.run(main(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else "127.0.0.1:50051"))
