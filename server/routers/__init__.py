"""One APIRouter per resource; all are mounted under ``/api``."""
