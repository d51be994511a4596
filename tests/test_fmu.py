"""FMU plants: an FMI 2.0 co-simulation FMU that the test compiles itself (C, gcc) as a board's plant.

The FMU is a mass-spring-damper, m x'' = F - k x - c v, stepped by semi-implicit Euler in
sub-steps of its communication step; inputs F, outputs x and v, parameters m, k, c.
"""

from __future__ import annotations

import shutil
import subprocess
import time
import zipfile
from pathlib import Path

import pytest

fmpy = pytest.importorskip("fmpy")

from rig import devices, registry  # noqa: E402
from rig.errors import ConfigError  # noqa: E402

GUID = "{8c4e810f-3df3-4a00-8276-176fa3c9f000}"
C_SOURCE = r"""
#include <stdlib.h>
#include <string.h>
#include "fmi2Functions.h"

typedef struct { double x, v, F, m, k, c; } Model;  /* value references 0..5 */

static void init(Model *s) { s->x = 0; s->v = 0; s->F = 0; s->m = 1.0; s->k = 40.0; s->c = 4.0; }

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean l, size_t n, const fmi2String cat[]) { return fmi2OK; }
fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String loc,
                              const fmi2CallbackFunctions *f, fmi2Boolean vis, fmi2Boolean log) {
    Model *s = calloc(1, sizeof(Model)); init(s); return s;
}
void fmi2FreeInstance(fmi2Component c) { free(c); }
fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tol, fmi2Real t, fmi2Real t0, fmi2Boolean stop, fmi2Real t1) { return fmi2OK; }
fmi2Status fmi2EnterInitializationMode(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2Terminate(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) { init((Model *)c); return fmi2OK; }
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real value[]) {
    double *v = (double *)c; for (size_t i = 0; i < n; i++) { if (vr[i] > 5) return fmi2Error; value[i] = v[vr[i]]; }
    return fmi2OK;
}
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real value[]) {
    double *v = (double *)c; for (size_t i = 0; i < n; i++) { if (vr[i] > 5) return fmi2Error; v[vr[i]] = value[i]; }
    return fmi2OK;
}
fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noPrior) {
    Model *s = (Model *)c; int n = 10; double dt = h / n;
    for (int i = 0; i < n; i++) { s->v += dt * (s->F - s->k * s->x - s->c * s->v) / s->m; s->x += dt * s->v; }
    return fmi2OK;
}
#define UNSUPPORTED(decl) decl { return fmi2Error; }
UNSUPPORTED(fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]))
UNSUPPORTED(fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]))
UNSUPPORTED(fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]))
UNSUPPORTED(fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]))
UNSUPPORTED(fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]))
UNSUPPORTED(fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]))
UNSUPPORTED(fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s))
UNSUPPORTED(fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s))
UNSUPPORTED(fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s))
UNSUPPORTED(fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n))
UNSUPPORTED(fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n))
UNSUPPORTED(fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s))
UNSUPPORTED(fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu, const fmi2ValueReference z[], size_t nz, const fmi2Real dv[], fmi2Real df[]))
UNSUPPORTED(fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], const fmi2Real v[]))
UNSUPPORTED(fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], fmi2Real v[]))
UNSUPPORTED(fmi2Status fmi2CancelStep(fmi2Component c))
UNSUPPORTED(fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *v))
UNSUPPORTED(fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *v))
UNSUPPORTED(fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer *v))
UNSUPPORTED(fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v))
UNSUPPORTED(fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String *v))
"""
MODEL_DESCRIPTION = f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="msd" guid="{GUID}" numberOfEventIndicators="0">
  <CoSimulation modelIdentifier="msd" canHandleVariableCommunicationStepSize="true"/>
  <ModelVariables>
    <ScalarVariable name="x" valueReference="0" causality="output" variability="continuous" initial="exact"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="v" valueReference="1" causality="output" variability="continuous" initial="exact"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="F" valueReference="2" causality="input" variability="continuous"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="m" valueReference="3" causality="parameter" variability="fixed"><Real start="1"/></ScalarVariable>
    <ScalarVariable name="k" valueReference="4" causality="parameter" variability="fixed"><Real start="40"/></ScalarVariable>
    <ScalarVariable name="c" valueReference="5" causality="parameter" variability="fixed"><Real start="4"/></ScalarVariable>
  </ModelVariables>
  <ModelStructure><Outputs><Unknown index="1"/><Unknown index="2"/></Outputs></ModelStructure>
</fmiModelDescription>
"""
MAP = """
name = "msd"
node_id = 5
duration = 3.0
skip = 1.0
[start]
c = 20.0  # a damped plant: the start values reach the FMU
[[sensor]]
signal = "Position"
variable = "x"
min = -0.5
max = 0.5
unit = "m"
[[sensor]]
signal = "Velocity"
variable = "v"
min = -5.0
max = 5.0
unit = "m/s"
[[command]]
signal = "Force"
variable = "F"
min = -20.0
max = 20.0
unit = "N"
safe = 0.0
[reference]
value = 0.1
[law]
kp = 100.0
ki = 300.0
"""


@pytest.fixture(scope="module")
def fmu_file(tmp_path_factory) -> Path:
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler to build the test FMU")
    work = tmp_path_factory.mktemp("fmu")
    (work / "msd.c").write_text(C_SOURCE)
    headers = Path(fmpy.__file__).parent / "c-code"  # fmpy ships the FMI 2.0 headers
    lib = work / "msd.so"
    subprocess.run([cc, "-shared", "-fPIC", "-O2", f"-I{headers}", "-o", str(lib), str(work / "msd.c")],
                   check=True, timeout=120)
    fmu = work / "msd.fmu"
    with zipfile.ZipFile(fmu, "w") as z:
        z.writestr("modelDescription.xml", MODEL_DESCRIPTION)
        z.write(lib, "binaries/linux64/msd.so")
        z.write(work / "msd.c", "sources/msd.c")
    return fmu


@pytest.fixture
def msd(fmu_file, tmp_path):
    from rig import fmu
    (tmp_path / "map.toml").write_text(MAP)
    spec = fmu.register(tmp_path / "map.toml", fmu_file)
    yield spec
    devices.unregister(spec.name)


def test_fmu_board_steps_the_plant(msd):
    dev = registry.make_device("msd")
    dev.apply({"Force": 4.0})
    for _ in range(6000):  # 12 decay time constants (2 m / c = 0.5 s)
        dev.step()
    assert dev.sense()["Position"] == pytest.approx(4.0 / 40.0, rel=1e-3)  # the static deflection F / k
    stats = dev.step_time_us()
    print(f"FMU fmi2DoStep per tick: mean {stats['mean']:.2f} us, max {stats['max']:.1f} us "
          f"over {stats['steps']:.0f} ticks")
    dev.reset()
    assert dev.sense()["Position"] == 0.0
    dev.close()


def test_generated_dbc_and_protocol(msd):
    from rig.protocol import load_protocol
    proto = load_protocol("msd")
    assert (proto.sensors.frame_id, proto.command.frame_id, proto.heartbeat.frame_id) == (0x185, 0x205, 0x705)
    data = proto.command.encode({"Force": 3.0, "Enable": 1, "ResetFault": 0}, counter=2)
    assert proto.command.decode(data)["Force"] == pytest.approx(3.0, abs=20 / 32767)


def test_lockstep_closed_loop_and_firmware_behaviour(msd):
    from rig.api import Rig
    result = Rig("msd").run(seconds=3)
    assert result.indices["IAPE"] < 5e-3  # m: the PI holds 100 mm within 5 mm after the 1 s start-up
    assert not result.fail_safe and result.e2e_errors == 0 and result.deadline_misses == 0
    # the generic board keeps the firmware's watchdog: all commands lost -> fail-safe, Force to 0
    lost = Rig("msd", faults=["drop:ids=0x205,start=1.0"]).run(seconds=2)
    assert lost.fail_safe and lost.counters["device"]["watchdog_trips"] >= 1
    assert lost.lockstep.firmware.device.u == [0.0]


def test_map_errors(fmu_file, tmp_path):
    from rig import fmu
    (tmp_path / "bad.toml").write_text(MAP.replace('variable = "x"', 'variable = "nope"'))
    with pytest.raises(ConfigError, match="has no variable 'nope'"):
        devices.register(fmu.load_map(tmp_path / "bad.toml", fmu_file), replace=True)
        registry.make_device("msd")
    devices.unregister("msd")
    with pytest.raises(ConfigError, match="no FMU"):
        fmu.load_map(tmp_path / "bad.toml")


@pytest.mark.realtime
def test_rig_device_fmu_on_a_bus(fmu_file, tmp_path):
    """``rig device fmu --fmu --map`` boots on a bus and answers NMT and commands."""
    from rig.bus import open_bus
    from rig.realtime.processes import Child, rig_argv
    from rig.realtime.timeouts import scaled
    (tmp_path / "map.toml").write_text(MAP)
    channel = f"fmu{id(tmp_path) & 0xFFFF:x}"
    server = Child("bus", rig_argv("bus", "serve", "--channel", channel), tmp_path / "bus.log").start()
    device = None
    try:
        deadline = time.monotonic() + scaled(15)
        bus = None
        while bus is None:
            try:
                bus = open_bus(interface="hilrig", channel=channel)
            except Exception:
                assert time.monotonic() < deadline, server.tail()
                time.sleep(0.05)
        device = Child("device", rig_argv("device", "fmu", "--fmu", str(fmu_file), "--map",
                                          str(tmp_path / "map.toml"), "--interface", "hilrig", "--channel",
                                          channel, "--realtime", "off", "--auto-start"),
                       tmp_path / "device.log").start()
        seen = None
        while seen is None:
            msg = bus.recv(1.0)
            if msg is not None and msg.arbitration_id == 0x185:
                seen = msg
            assert device.alive(), device.tail()
            assert time.monotonic() < deadline + scaled(15), "no sensor frame from the FMU board"
        bus.shutdown()
    finally:
        if device is not None:
            device.stop()
        server.stop()
