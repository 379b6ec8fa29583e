//! The HAL contract tests, run against the simulated machine.

use hal::contract::Fixture;
use sim_hal::{MachineSpec, SimMachine, SimParams};

fn machine() -> SimMachine {
    let spec = MachineSpec {
        sample_rate: hal::bridge::SampleRate::from_divisor(5).unwrap(),
        ..MachineSpec::default()
    };
    SimMachine::new(
        spec,
        SimParams {
            time_scale: 10.0,
            block_samples: 200,
            ..SimParams::default()
        },
    )
}

fn fixture<D>(m: &SimMachine, device: D) -> Fixture<D> {
    Fixture {
        device,
        clock: m.clock(),
        guard: Box::new(m.clone()),
    }
}

mod stepper {
    use super::*;
    hal::stepper_contract_tests!(async {
        let m = machine();
        fixture(&m, m.stepper())
    });
}

mod piezo {
    use super::*;
    hal::piezo_contract_tests!(async {
        let m = machine();
        fixture(&m, m.piezo())
    });
}

mod bridge {
    use super::*;
    hal::bridge_contract_tests!(async {
        let m = machine();
        fixture(&m, m.bridges())
    });
}

mod platform {
    use super::*;
    hal::platform_contract_tests!(async {
        let m = machine();
        fixture(&m, m.platform())
    });
}
