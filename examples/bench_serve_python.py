"""The minimal Python reward evaluator people write today, for `bench_serve`'s comparison:
the standard library's threaded HTTP server and `exec()` of a Python reward equivalent to the
bench's Rust snippet. POST /evaluate with {"transitions": [...]} (the serve API's JSON shape)
answers {"rewards": [...], "components": {...}}. Prints `listening on PORT` when ready."""

import json
import sys
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

REWARD = '''
def compute_reward(t, c):
    c["upright"] = 1.0 - abs(t["next_obs"][2])
    c["centered"] = -abs(t["next_obs"][0])
    return c["upright"] + 0.1 * c["centered"]
'''

namespace = {}
exec(REWARD, namespace)
compute_reward = namespace["compute_reward"]


class Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"  # keep-alive, as the Rust side's client uses
    disable_nagle_algorithm = True  # else each answer waits on the peer's delayed ACK (40 ms)

    def do_POST(self):
        body = self.rfile.read(int(self.headers.get("Content-Length", "0")))
        try:
            transitions = json.loads(body)["transitions"]
            rewards, upright, centered = [], [], []
            for t in transitions:
                c = {}
                rewards.append(compute_reward(t, c))
                upright.append(c["upright"])
                centered.append(c["centered"])
            out = json.dumps({"rewards": rewards, "components": {"upright": upright, "centered": centered}}).encode()
            self.send_response(200)
        except Exception as e:  # the evaluator people write: any error is a 400
            out = json.dumps({"error": str(e)}).encode()
            self.send_response(400)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(out)))
        self.end_headers()
        self.wfile.write(out)

    def log_message(self, *args):
        pass


server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
print(f"listening on {server.server_address[1]}", flush=True)
try:
    server.serve_forever()
except KeyboardInterrupt:
    sys.exit(0)
