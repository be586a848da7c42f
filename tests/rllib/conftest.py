import sys
from pathlib import Path

# The oracle and the server helper are shared with the main suite.
sys.path.insert(0, str(Path(__file__).parents[1] / "python"))
