//! The HAL contract tests, run against the simulated machine.

use hal::bridge::SampleRate;
use hal::contract::Fixture;
use hal::piezo::PiezoLimits;
use hal::stepper::AxisLimits;
use sim_hal::{MachineSpec, SimMachine, SimParams};

fn machine() -> SimMachine {
    let spec = MachineSpec {
        axis: AxisLimits {
            min_mm: 0.0,
            max_mm: 320.0,
            max_feed_mm_s: 150.0,
        },
        piezo: PiezoLimits {
            min_v: 0.0,
            max_v: 10.0,
            slew_v_per_s: 50.0,
            amplifier_gain: 15.0,
        },
        sample_rate: SampleRate::from_divisor(5).unwrap(),
        stroke_left_um: 63.8,
        stroke_right_um: 72.5,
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
