"""Files in and out: scenario TOML files (`scenario_file`) and every writer (`files`)."""

from .files import (
    JOB_MARKER as JOB_MARKER,
    atomic_write_bytes as atomic_write_bytes,
    csv_bytes as csv_bytes,
    ensure_writable_dir as ensure_writable_dir,
    figure_bytes as figure_bytes,
    json_bytes as json_bytes,
    json_float as json_float,
    npz_bytes as npz_bytes,
    prepare_out_dir as prepare_out_dir,
    read_job_marker as read_job_marker,
    to_jsonable as to_jsonable,
    write_csv as write_csv,
    write_figure as write_figure,
    write_job_marker as write_job_marker,
    write_json as write_json,
    write_npz as write_npz,
)
from .scenario_file import (
    SCHEMA as SCHEMA,
    SOLVERS as SOLVERS,
    check_plausible as check_plausible,
    load_scenario as load_scenario,
    read_scenario as read_scenario,
    read_toml as read_toml,
    scenario_from_dict as scenario_from_dict,
    scenario_to_dict as scenario_to_dict,
    scenario_to_toml as scenario_to_toml,
    solver_from_name as solver_from_name,
    solver_name as solver_name,
    write_scenario_toml as write_scenario_toml,
)
