"""progress: one line per event of a batch of runs, with elapsed and expected time left."""

import threading

from ebike_abs_tuner.progress import RunProgress, clock_text


class FakeClock:
    def __init__(self):
        self.now_s = 100.0

    def __call__(self):
        return self.now_s


def test_clock_text():
    assert clock_text(0.4) == '0:00'
    assert clock_text(65.0) == '1:05'
    assert clock_text(3725.0) == '1:02:05'
    assert clock_text(float('nan')) == '?'


def test_lines_of_a_batch_with_time_left():
    clock, lines = FakeClock(), []
    progress = RunProgress(4, 2, lines.append, heartbeat_s=15.0, clock=clock)
    progress.started('ice-abs', 'ABS on (CBM)')
    progress.started('ice-off', 'ABS off')
    assert lines[0].startswith('  start ice-abs') and 'running: ice-abs |' in lines[0]
    assert 'running: ice-abs, ice-off | 0:00 elapsed' in lines[1] and 'left' not in lines[1]
    clock.now_s += 10.0
    progress.tick()
    assert len(lines) == 2, 'no heartbeat before 15 s of silence'
    progress.feedback('ice-abs', 4.1, 20.0 / 3.6)
    clock.now_s += 6.0
    progress.tick()
    assert lines[2] == '  ..... ice-abs 4.10 s sim 20.0 km/h, ice-off starting | 0:16 elapsed'
    clock.now_s += 44.0  # 60 s in: ice-off done
    progress.finished('ice-off', 'ABS off', '57.794 m to 8 km/h')
    # mean 60 s per run; ice-abs used 60 of them, two more wait: (0 + 2 x 60) / 2 jobs
    assert lines[3].startswith('[ 1/4] ice-off')
    assert lines[3].endswith('57.794 m to 8 km/h | 1:00 elapsed, ~1:00 left')
    progress.started('snow-abs', 'ABS on (CBM)')
    assert lines[4].endswith('running: ice-abs, snow-abs | 1:00 elapsed, ~1:00 left')
    for name in ('ice-abs', 'snow-abs'):
        clock.now_s += 30.0
        progress.finished(name, 'x', 'FAILED: boom')
    progress.started('wet-abs', 'ABS on (CBM)')
    clock.now_s += 30.0
    progress.finished('wet-abs', 'x', 'done')
    assert lines[-1].startswith('[ 4/4] wet-abs') and lines[-1].endswith('| 2:30 elapsed')
    assert progress.done == 4


def test_reports_from_threads_are_whole_lines():
    lines = []
    progress = RunProgress(40, 8, lines.append)

    def worker(index):
        progress.started(f'run{index}', 'ABS off')
        progress.feedback(f'run{index}', 0.5, 5.0)
        progress.finished(f'run{index}', 'ABS off', 'ok')

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(40)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    done = [line for line in lines if line.startswith('[')]
    assert len(lines) == 80 and len(done) == 40
    assert sorted(int(line[1:3]) for line in done) == list(range(1, 41))
