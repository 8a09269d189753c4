# PyTorch CPU's train step of the plain (unmasked) ProcGen conv net (SPEC 2.3 without masks) at
# the IMPALA learner's batch, the anchor `maskrl bench nn --torch-python` times beside its own
# masked step: a lower bound for a masked step in PyTorch. Prints {"median_ms": ...}.
# Usage: python torch_cnn_step.py BATCH THREADS SECONDS
import json, sys, time

import torch

batch, threads, seconds = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
torch.manual_seed(0)
torch.set_num_threads(threads)


class Cnn(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.c1 = torch.nn.Conv2d(3, 32, 8, 4)
        self.c2 = torch.nn.Conv2d(32, 64, 4, 2)
        self.c3 = torch.nn.Conv2d(64, 64, 3, 1)
        self.fc = torch.nn.Linear(1024, 512)
        self.policy = torch.nn.Linear(528, 15)
        self.baseline = torch.nn.Linear(528, 1)

    def forward(self, x, extra):
        x = torch.relu(self.c3(torch.relu(self.c2(torch.relu(self.c1(x))))))
        x = torch.cat([torch.relu(self.fc(x.flatten(1))), extra], 1)
        return self.policy(x), self.baseline(x)


net = Cnn()
opt = torch.optim.RMSprop(net.parameters(), lr=4e-4, eps=0.01)
x = torch.rand(batch, 3, 64, 64)
extra = torch.rand(batch, 16)
actions = torch.randint(0, 15, (batch,))
returns = torch.randn(batch, 1)


def step():
    logits, value = net(x, extra)
    log_pi = torch.log_softmax(logits, -1).gather(1, actions[:, None])
    loss = -(log_pi * returns).sum() + 0.5 * (value - returns).pow(2).sum()
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(net.parameters(), 40.0)
    opt.step()


for _ in range(3):
    step()
times, start = [], time.perf_counter()
while len(times) < 5 or time.perf_counter() - start < seconds:
    t = time.perf_counter()
    step()
    times.append(time.perf_counter() - t)
times.sort()
print(json.dumps({"median_ms": times[len(times) // 2] * 1e3, "torch": torch.__version__}))
