"""`kpgen select` as a process ends without finalising the interpreter, yet keeps its exit
status, its messages and the atexit handlers."""

import subprocess
import sys

PROGRAM = """
import atexit, sys

class Finalised:
    def __del__(self):
        print("finalised")

held = Finalised()  # a module global: only the interpreter's teardown deletes it
atexit.register(lambda: print("atexit ran"))
print("buffered before the command", end=" | ")
sys.argv = ["kpgen", *sys.argv[1:]]
from kpgen.cli.main import main
main()
"""


def run(*args):
    return subprocess.run([sys.executable, "-c", PROGRAM, *args], capture_output=True, text=True, timeout=120)


def test_select_exits_with_its_status_message_and_atexit_handlers_but_no_teardown(tmp_path):
    done = run("select", "--mesh", str(tmp_path / "missing.ply"), "--out", str(tmp_path / "out"))
    assert done.returncode == 2
    assert done.stderr.strip() == f"kpgen: error: {tmp_path / 'missing.ply'}: no such file"
    assert done.stdout == "buffered before the command | atexit ran\n"  # flushed; no "finalised"


def test_other_commands_end_as_python_ends_them(tmp_path):
    done = run("info", "--mesh", str(tmp_path / "missing.ply"))
    assert done.returncode == 2
    assert done.stdout.endswith("atexit ran\nfinalised\n")
